//! Loading weights: every bad file gives an error that names the file or the
//! tensor, with what was expected and what was found.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use mgdt::{Config, Error, Weights};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/tiny/model.safetensors")
}

/// Rewrites the fixture with `edit` applied to its tensors and metadata.
fn rewritten(
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) -> (tempfile::TempDir, PathBuf) {
    let bytes = std::fs::read(fixture()).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let mut tensors: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<_> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("edited.safetensors");
    safetensors::serialize_to_file(views, Some(meta), &path).unwrap();
    (dir, path)
}

#[test]
fn the_fixture_loads_with_its_config() {
    let w = Weights::load(fixture()).unwrap();
    assert_eq!(w.config(), &Config::tiny());
}

#[test]
fn a_missing_tensor_is_named_with_its_shape() {
    let name = "decision_transformer/~/sequence/h1_mlp/linear/w";
    let (_d, path) = rewritten(|t, _| t.retain(|(n, ..)| n != name));
    match Weights::load(&path).unwrap_err() {
        e @ Error::MissingTensor { .. } => {
            let msg = e.to_string();
            assert!(msg.contains(name) && msg.contains("[128, 512]"), "{msg}");
        }
        e => panic!("unexpected error {e}"),
    }
}

#[test]
fn a_misshaped_tensor_reports_expected_and_found() {
    let name = "decision_transformer/act_linear/w";
    let (_d, path) = rewritten(|t, _| {
        let e = t.iter_mut().find(|(n, ..)| n == name).unwrap();
        e.2 = vec![64, 36]; // same number of values, wrong shape
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains(name) && msg.contains("[64, 36]") && msg.contains("[128, 18]"),
        "{msg}"
    );
}

#[test]
fn an_unknown_tensor_is_rejected() {
    let (_d, path) = rewritten(|t, _| {
        t.push((
            "decision_transformer/extra/w".into(),
            Dtype::F32,
            vec![1],
            vec![0; 4],
        ))
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("decision_transformer/extra/w") && msg.contains("edited.safetensors"),
        "{msg}"
    );
}

#[test]
fn a_non_f32_tensor_is_rejected() {
    let name = "decision_transformer/ret_linear/b";
    let (_d, path) = rewritten(|t, _| {
        let e = t.iter_mut().find(|(n, ..)| n == name).unwrap();
        e.1 = Dtype::I32;
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(msg.contains(name) && msg.contains("I32"), "{msg}");
}

#[test]
fn config_metadata_is_required_and_checked() {
    let (_d, path) = rewritten(|_, m| {
        m.remove("mgdt.num_heads");
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("mgdt.num_heads") && msg.contains("missing"),
        "{msg}"
    );
    // A config that disagrees with the tensors: every shape is checked against it.
    let (_d, path) = rewritten(|_, m| {
        m.insert("mgdt.num_layers".into(), "3".into());
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("h2_"),
        "the first absent layer's tensor is named: {msg}"
    );
}

#[test]
fn truncated_and_missing_files_name_the_file() {
    let bytes = std::fs::read(fixture()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cut.safetensors");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("cut.safetensors") && msg.contains("not a valid safetensors"),
        "{msg}"
    );
    std::fs::write(&path, b"definitely not safetensors").unwrap();
    assert!(matches!(Weights::load(&path), Err(Error::Format { .. })));
    let missing = dir.path().join("nope.safetensors");
    let msg = Weights::load(&missing).unwrap_err().to_string();
    assert!(msg.contains("nope.safetensors"), "{msg}");
}

#[test]
fn saved_random_weights_load_back_identically() {
    let c = Config {
        d_model: 64,
        num_heads: 1,
        num_layers: 1,
        window: 2,
        ..Config::tiny()
    };
    let w = Weights::random(&c, 5).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.safetensors");
    w.save(&path).unwrap();
    let back = Weights::load(&path).unwrap();
    assert_eq!(back.config(), &c);
    for (name, _) in mgdt::weights::expected_shapes(&c) {
        let a: Vec<f32> = w
            .get(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let b: Vec<f32> = back
            .get(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a, b, "{name}");
    }
}

/// A model without a reward head, as the converter writes it: no reward
/// embedding (`embed_2`) and no reward head (`rew_linear`), 38 tokens per
/// timestep. One with the embedding but no head is another architecture.
#[test]
fn a_model_without_reward_head_loads_and_its_reward_embedding_would_be_unexpected() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/tiny-noreward/model.safetensors");
    let w = Weights::load(&path).unwrap();
    let c = w.config();
    assert!(!c.predict_reward);
    assert_eq!((c.d_model, c.num_heads, c.tokens_per_step()), (64, 1, 38));
    assert!(w
        .get("decision_transformer/~_embed_inputs/embed_2/embeddings")
        .is_err());
    assert!(w.get("decision_transformer/rew_linear/w").is_err());
    // The tiny fixture (with a reward head) relabelled as having none.
    let (_d, path) = rewritten(|_, m| {
        m.insert("mgdt.predict_reward".into(), "false".into());
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("unexpected tensor")
            && (msg.contains("embed_2") || msg.contains("rew_linear")),
        "{msg}"
    );
}

/// The shapes only show `num_heads * key_size`: a file that claims 4 heads
/// of 32 where the rule gives 2 of 64 loads only when it says it overrides
/// the rule.
#[test]
fn other_heads_need_the_override_in_the_metadata() {
    let (_d, path) = rewritten(|_, m| {
        m.insert("mgdt.num_heads".into(), "4".into());
        m.insert("mgdt.key_size".into(), "32".into());
    });
    let msg = Weights::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("edited.safetensors")
            && msg.contains("mgdt.head_rule")
            && msg.contains("--override-head-rule"),
        "{msg}"
    );
    let (_d, path) = rewritten(|_, m| {
        m.insert("mgdt.num_heads".into(), "4".into());
        m.insert("mgdt.key_size".into(), "32".into());
        m.insert("mgdt.head_rule".into(), "override".into());
    });
    let c = Weights::load(&path).unwrap().config().clone();
    assert_eq!((c.num_heads, c.key_size), (4, 32));
}

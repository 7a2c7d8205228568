"""The cluster files of deploy/: the Kubernetes Jobs' API rules and index
wiring, and the Slurm scripts' static properties and input checks.

The Slurm scripts' behaviour at the time limit, on requeue and in the report
is tested on a real Slurm by the opt-in tools/slurm-test.sh; here only what
needs no Slurm: syntax, the directives and calls the issue asks for, and the
checks the scripts make before any Slurm command.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from conftest import REPO

DEPLOY = REPO / "deploy"
SLURM = DEPLOY / "slurm"
PAPER_JOB = DEPLOY / "kubernetes" / "mtro-paper-job.yaml"
REPORT_JOB = DEPLOY / "kubernetes" / "mtro-report-job.yaml"


def load(path: Path) -> dict:
    with path.open() as f:
        docs = [d for d in yaml.safe_load_all(f) if d is not None]
    assert len(docs) == 1, f"{path}: expected one document, found {len(docs)}"
    return docs[0]


def container(job: dict) -> dict:
    cs = job["spec"]["template"]["spec"]["containers"]
    assert len(cs) == 1, "one container per pod"
    return cs[0]


def env(c: dict) -> dict[str, str]:
    return {e["name"]: e["value"] for e in c.get("env", [])}


def script(c: dict) -> str:
    """The shell script of a `sh -c SCRIPT` container."""
    assert c["command"] == ["/bin/sh", "-c"], c["command"]
    assert len(c["args"]) == 1
    return c["args"][0]


def run_script(text: str, environ: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess:
    """Runs a container's script with /bin/sh, mtro-run replaced by a program
    that prints its arguments one per line (the manifests' wiring is what is
    under test, not mtro-run)."""
    echo = tmp_path / "print-args"
    echo.write_text('#!/bin/sh\nfor a; do printf "%s\\n" "$a"; done\n')
    echo.chmod(0o755)
    assert text.count("/usr/local/bin/mtro-run") == 1, "mtro-run by its absolute path, once"
    text = text.replace("/usr/local/bin/mtro-run", str(echo))
    return subprocess.run(
        ["/bin/sh", "-c", text],
        env={"PATH": os.environ["PATH"], **environ},
        capture_output=True,
        text=True,
        timeout=30,
    )


# ---------------------------------------------------------------- Kubernetes


def test_paper_job_follows_the_job_api_rules():
    job = load(PAPER_JOB)
    assert (job["apiVersion"], job["kind"]) == ("batch/v1", "Job")
    spec = job["spec"]
    pod = spec["template"]["spec"]
    assert spec["completionMode"] == "Indexed"
    # backoffLimitPerIndex needs an Indexed Job; podFailurePolicy needs
    # restartPolicy Never, and with it podReplacementPolicy may only be Failed
    # (the Job API's validation).
    assert isinstance(spec["backoffLimitPerIndex"], int) and spec["backoffLimitPerIndex"] >= 1
    assert pod["restartPolicy"] == "Never"
    assert spec["podReplacementPolicy"] == "Failed"
    rules = spec["podFailurePolicy"]["rules"]
    names = {c["name"] for c in pod["containers"]}
    for r in rules:
        assert r["action"] in {"Ignore", "FailIndex", "FailJob", "Count"}, r
        assert ("onExitCodes" in r) != ("onPodConditions" in r), f"exactly one requirement per rule: {r}"
        if "onExitCodes" in r:
            ec = r["onExitCodes"]
            assert ec.get("containerName", next(iter(names))) in names
            assert ec["operator"] in {"In", "NotIn"}
            values = ec["values"]
            assert values == sorted(set(values)), "ordered, no duplicates"
            assert ec["operator"] != "In" or 0 not in values, "In may not list 0"
    # An eviction / pre-emption / drain does not use up the index's retries.
    assert {"action": "Ignore", "onPodConditions": [{"type": "DisruptionTarget"}]} in rules
    # A user error (exit 2) fails its index at once.
    fail_index = [r for r in rules if r["action"] == "FailIndex"]
    assert [r["onExitCodes"]["values"] for r in fail_index] == [[2]]
    # Time for mtro-run to stop at the next step after SIGTERM.
    assert pod["terminationGracePeriodSeconds"] >= 60


@pytest.mark.parametrize("index", [0, 17, 63])
def test_paper_job_wires_the_completion_index_to_the_shard(index, tmp_path):
    job = load(PAPER_JOB)
    c = container(job)
    e = env(c)
    n = job["spec"]["completions"]
    assert int(e["SHARDS"]) == n, "SHARDS must equal completions"
    text = script(c)
    assert "${JOB_COMPLETION_INDEX}" in text
    p = run_script(text, {**e, "JOB_COMPLETION_INDEX": str(index)}, tmp_path)
    assert p.returncode == 0, p.stderr
    argv = p.stdout.splitlines()
    flag = {a: argv[i + 1] for i, a in enumerate(argv[:-1]) if a.startswith("--")}
    assert flag["--shard"] == f"{index}/{n}"
    assert flag["--out"] == f"{e['RUN']}/shard-{index}"
    assert "--resume" in argv
    assert flag["--threads"] == str(c["resources"]["requests"]["cpu"])
    # The volume's paths.
    mount = c["volumeMounts"][0]["mountPath"]
    for f in ("--out", "--weights", "--stats"):
        assert flag[f].startswith(mount + "/"), f"{f} {flag[f]} outside the volume {mount}"


def test_report_job_merges_every_shard_of_the_paper_job(tmp_path):
    paper, report = load(PAPER_JOB), load(REPORT_JOB)
    n = paper["spec"]["completions"]
    pe, re_ = env(container(paper)), env(container(report))
    assert int(re_["SHARDS"]) == n and re_["RUN"] == pe["RUN"]
    claim = lambda j: j["spec"]["template"]["spec"]["volumes"][0]["persistentVolumeClaim"]["claimName"]  # noqa: E731
    assert claim(report) == claim(paper)
    assert report["spec"]["template"]["spec"]["restartPolicy"] == "Never"
    text = script(container(report))
    assert "--allow-partial" not in text, "the report must fail on an incomplete run"

    run = tmp_path / "runs"
    for i in range(n):
        (run / f"shard-{i}").mkdir(parents=True)
        (run / f"shard-{i}" / "run.json").write_text("{}")
    p = run_script(text, {"SHARDS": str(n), "RUN": str(run)}, tmp_path)
    assert p.returncode == 0, p.stderr
    argv = p.stdout.splitlines()
    assert argv[0] == "report"
    assert argv[1 : n + 1] == [f"{run}/shard-{i}" for i in range(n)], "every shard, in order"
    assert argv[n + 1 :] == ["--out", f"{run}/summary", "--plot"]

    # Shards that never started: named, non-zero, mtro-run not called.
    for i in (5, 40):
        (run / f"shard-{i}" / "run.json").unlink()
    p = run_script(text, {"SHARDS": str(n), "RUN": str(run)}, tmp_path)
    assert p.returncode == 1
    assert p.stdout == ""
    assert "INCOMPLETE" in p.stderr and "I = 5 40" in p.stderr, p.stderr


# ---------------------------------------------------------------- Slurm


def sbatch_directives(path: Path) -> list[str]:
    return [line[len("#SBATCH ") :].strip() for line in path.read_text().splitlines() if line.startswith("#SBATCH ")]


@pytest.mark.parametrize("name", ["mtro-paper.sbatch", "report.sbatch", "submit.sh"])
def test_slurm_script_parses_and_is_executable(name):
    path = SLURM / name
    p = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert os.access(path, os.X_OK), f"{path} is not executable"


def test_slurm_array_requeues_itself_at_the_time_limit():
    d = sbatch_directives(SLURM / "mtro-paper.sbatch")
    assert "--requeue" in d
    # SIGTERM to the batch shell (B:) well before the time limit.
    sig = [x for x in d if x.startswith("--signal=")]
    assert len(sig) == 1 and re.fullmatch(r"--signal=B:TERM@(\d+)", sig[0]), sig
    assert int(sig[0].rsplit("@", 1)[1]) >= 60
    # A requeued task appends to its log instead of truncating it.
    assert "--open-mode=append" in d
    # No fixed log folder: submit.sh puts the logs under $RUN.
    assert not [x for x in d if x.startswith(("--output", "--error", "-o", "-e"))], d
    text = (SLURM / "mtro-paper.sbatch").read_text()
    # The array task's own id (a bare SLURM_JOB_ID can be the whole array's).
    assert 'task="${SLURM_ARRAY_JOB_ID' in text and '}_${SLURM_ARRAY_TASK_ID}"' in text
    assert 'scontrol requeue "$task"' in text
    assert "trap on_term TERM" in text
    assert 'kill -TERM "$child"' in text
    # Both the 130 of today's mtro-run and the 128 + SIGTERM of the issue.
    assert re.search(r"^\s*130 \| 143\)", text, re.M)


def test_slurm_scripts_use_run_and_absolute_binaries():
    for name in ("mtro-paper.sbatch", "report.sbatch"):
        text = (SLURM / name).read_text()
        assert "runs/paper/logs" not in text
        assert 'RUN=$(abs "${RUN:-runs/paper}")' in text
        assert 'MTRO_RUN=$(abs "${MTRO_RUN:-target/release/mtro-run}")' in text
        # mtro-run is started only through the absolute $MTRO_RUN.
        assert '"$MTRO_RUN" ' in text
        assert not re.search(r"^\s*(exec\s+)?(\./)?(target/release/)?mtro-run\b", text, re.M)
    submit = (SLURM / "submit.sh").read_text()
    assert '--dependency="afterany:$array"' in submit
    assert 'MTRO_RUN=$(realpath -m -- "${MTRO_RUN:-$repo/target/release/mtro-run}")' in submit
    assert '--output="$RUN/logs/%A_%a.log"' in submit
    report = (SLURM / "report.sbatch").read_text()
    call = [line for line in report.splitlines() if '"$MTRO_RUN" report ' in line]
    assert len(call) == 1 and '"${dirs[@]}" --out "$RUN/summary"' in call[0], call
    assert "--allow-partial" not in call[0], "the report must fail on an incomplete run"


def slurm_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    exe = tmp_path / "mtro-run"
    if not exe.exists():
        exe.write_text("#!/bin/sh\nexit 0\n")
        exe.chmod(0o755)
    base = {
        "PATH": os.environ["PATH"],
        "SLURM_SUBMIT_DIR": str(tmp_path),
        "MTRO_RUN": str(exe),
        "RUN": str(tmp_path / "run"),
    }
    return {**base, **extra}


def test_report_sbatch_names_the_missing_shards(tmp_path):
    run = tmp_path / "run"
    for i in (0, 2):
        (run / f"shard-{i}").mkdir(parents=True)
        (run / f"shard-{i}" / "run.json").write_text("{}")
    p = subprocess.run(
        ["bash", str(SLURM / "report.sbatch")],
        env=slurm_env(tmp_path, SHARDS="4"),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert p.returncode == 1, p.stderr
    assert "INCOMPLETE: 2 of 4 shards" in p.stderr and "I = 1,3" in p.stderr, p.stderr
    assert "TASKS=1,3 SHARDS=4" in p.stderr


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"SHARDS": "4", "SLURM_ARRAY_TASK_ID": "4"}, "array task 4 is not a shard of SHARDS=4"),
        ({"SHARDS": "x"}, "SHARDS=x: expected the shard count N"),
        ({"MTRO_RUN": "/nonexistent/mtro-run"}, "MTRO_RUN=/nonexistent/mtro-run: expected the mtro-run binary"),
        ({"MTRO_RUN": "bin/mtro-run"}, "MTRO_RUN={tmp}/bin/mtro-run: expected"),
    ],
)
def test_paper_sbatch_refuses_bad_settings_before_starting(tmp_path, extra, message):
    e = slurm_env(tmp_path, SLURM_ARRAY_JOB_ID="41", SLURM_ARRAY_TASK_ID="1")
    e.update(extra)
    p = subprocess.run(["bash", str(SLURM / "mtro-paper.sbatch")], env=e, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2, p.stderr
    assert message.format(tmp=tmp_path) in p.stderr, p.stderr
    assert not (tmp_path / "run").exists(), "nothing written before the checks pass"


def test_slurm_test_script_is_opt_in_and_parses():
    path = REPO / "tools" / "slurm-test.sh"
    p = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert os.access(path, os.X_OK)
    assert "slurm-test" not in (REPO / "tools" / "test.sh").read_text(), "not part of the default test command"
    # It drives the real scripts, not copies of them.
    assert "deploy/slurm/submit.sh" in path.read_text()

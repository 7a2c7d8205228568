# The paper's evaluation as a Kubernetes Indexed Job: pod with completion
# index I runs `mtro-run --shard I/N` (N = completions) into its own folder on
# a shared volume; the report Job below merges them. See deploy/README.md.
#
#   kubectl apply -f deploy/kubernetes/mtro-paper-job.yaml
#   kubectl wait --for=condition=complete job/mtro-paper --timeout=48h
#   kubectl apply -f deploy/kubernetes/mtro-report-job.yaml
apiVersion: batch/v1
kind: Job
metadata:
  name: mtro-paper
spec:
  completionMode: Indexed
  completions: 64          # N: keep equal to SHARDS below
  parallelism: 16          # pods at once
  backoffLimitPerIndex: 3  # a failed or evicted shard restarts alone (Kubernetes >= 1.29)
  template:
    spec:
      restartPolicy: Never
      # mtro-run stops at the next step on SIGTERM and keeps every finished
      # episode; the restarted pod continues with --resume.
      terminationGracePeriodSeconds: 120
      containers:
        - name: mtro-run
          image: registry.example.invalid/mtro:latest   # an image with target/release/mtro-run, the ROMs (ale-py) and this repo
          env:
            - name: SHARDS
              value: "64"
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec mtro-run
              --game paper39
              --strategy mgdt,naive,mtro-no-barp,mtro-no-derd,mtro
              --episodes 50 --seed 0
              --weights /data/weights/mgdt-200m.safetensors
              --stats /data/stats
              --threads 8 --batch 8
              --shard "${JOB_COMPLETION_INDEX}/${SHARDS}"
              --out "/data/runs/paper/shard-${JOB_COMPLETION_INDEX}"
              --resume
          resources:
            requests: { cpu: "8", memory: 16Gi }
            limits: { memory: 16Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: mtro-data   # ReadWriteMany: weights/, stats/, runs/

# The paper's evaluation as a Kubernetes Indexed Job: the pod with completion
# index I runs `mtro-run --shard I/N` (N = completions) into
# /data/runs/paper/shard-I on a shared volume; mtro-report-job.yaml merges
# them. See deploy/README.md.
#
#   kubectl apply -f deploy/kubernetes/mtro-paper-job.yaml
#   kubectl wait --for=condition=complete job/mtro-paper --timeout=48h
#   kubectl apply -f deploy/kubernetes/mtro-report-job.yaml
#
# Eviction, pre-emption and node drain: the kubelet sends SIGTERM, mtro-run
# stops cleanly within the grace period, the pod gets the DisruptionTarget
# condition, and a replacement pod for the same index (started only once
# the old one has fully ended) continues with --resume, without using up
# the index's retries. Needs Kubernetes >= 1.31 (podFailurePolicy with
# backoffLimitPerIndex; podReplacementPolicy).
apiVersion: batch/v1
kind: Job
metadata:
  name: mtro-paper
spec:
  completionMode: Indexed
  completions: 64          # N: keep equal to SHARDS below
  parallelism: 16          # pods at once
  backoffLimitPerIndex: 3  # a shard that fails restarts alone, at most 3 times
  # No replacement pod while the old one is still terminating: two pods of
  # one index would write one shard folder.
  podReplacementPolicy: Failed
  podFailurePolicy:        # (needs restartPolicy: Never)
    rules:
      # Evicted, pre-empted or drained: not the shard's fault, retry freely.
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
      # Exit status 2: a user or input error (flags, weights, statistics);
      # a retry would fail the same way.
      - action: FailIndex
        onExitCodes:
          containerName: mtro-run
          operator: In
          values: [2]
  template:
    spec:
      restartPolicy: Never
      # mtro-run stops at the next step on SIGTERM, keeps every finished
      # episode and exits (130 or 143); the next pod continues with --resume.
      terminationGracePeriodSeconds: 120
      containers:
        - name: mtro-run
          image: registry.example.invalid/mtro:latest   # an image with mtro-run at /usr/local/bin, the ROMs (ale-py)
          env:
            - name: SHARDS
              value: "64"  # N: keep equal to completions
            - name: RUN
              value: /data/runs/paper
          # JOB_COMPLETION_INDEX is set by the Job controller (Indexed mode).
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec /usr/local/bin/mtro-run
              --game paper39
              --strategy mgdt,naive,mtro-no-barp,mtro-no-derd,mtro
              --episodes 50 --seed 0
              --weights /data/weights/mgdt-200m.safetensors
              --stats /data/stats
              --threads 8 --batch 8
              --shard "${JOB_COMPLETION_INDEX}/${SHARDS}"
              --out "${RUN}/shard-${JOB_COMPLETION_INDEX}"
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

# Merges the shards written by mtro-paper-job.yaml into /data/runs/paper/summary
# and fails, listing what is missing, unless the run is complete.
apiVersion: batch/v1
kind: Job
metadata:
  name: mtro-report
spec:
  backoffLimit: 1
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: report
          image: registry.example.invalid/mtro:latest
          env:
            - name: SHARDS
              value: "64"  # N: the completions of mtro-paper-job.yaml
            - name: RUN
              value: /data/runs/paper
          # Every shard's folder by name (a glob would pass over a shard that
          # never started); then `mtro-run report` without --allow-partial
          # compares the episodes with the work list in run.json.
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -eu
              missing=""
              i=0
              while [ "$i" -lt "$SHARDS" ]; do
                if [ -f "$RUN/shard-$i/run.json" ]; then set -- "$@" "$RUN/shard-$i"; else missing="$missing $i"; fi
                i=$((i + 1))
              done
              if [ -n "$missing" ]; then
                echo "mtro-report: INCOMPLETE: no $RUN/shard-I/run.json for I =$missing (see kubectl get job mtro-paper -o jsonpath='{.status.failedIndexes}')" >&2
                exit 1
              fi
              exec /usr/local/bin/mtro-run report "$@" --out "$RUN/summary" --plot
          resources:
            requests: { cpu: "1", memory: 2Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: mtro-data

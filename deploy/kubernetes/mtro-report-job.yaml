# Merges the shards written by mtro-paper-job.yaml into one summary.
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
          command: ["/bin/sh", "-c"]
          args:
            - exec mtro-run report /data/runs/paper/shard-* --out /data/runs/paper/summary --plot
          resources:
            requests: { cpu: "1", memory: 2Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: mtro-data

# The merge step of deploy/k8s/campaign-job.yaml: one JUnit file, one results table (CSV,
# Arrow IPC) and one summary in /results/merged. Exit 1 (Job failed) when a run failed.
apiVersion: batch/v1
kind: Job
metadata:
  name: amb-hil-merge
  labels:
    app: amb-hil
spec:
  completions: 1
  backoffLimit: 0
  template:
    metadata:
      labels:
        app: amb-hil
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: amb-hil:latest
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          args:
            - exec hil merge /results/shard-* --out /results/merged
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: amb-hil-results

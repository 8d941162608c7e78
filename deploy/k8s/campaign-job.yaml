# A campaign as a Kubernetes Indexed Job: pod k runs shard k+1 of 4 (`hil campaign` reads
# JOB_COMPLETION_INDEX, set by the Job controller, and JOB_COMPLETIONS, set below to
# spec.completions) into its own directory of a shared volume; the merge Job then combines
# them. Apply the volume and the campaign, wait, then the merge:
#
#   kubectl apply -f deploy/k8s/campaign-job.yaml
#   kubectl wait --for=condition=complete --timeout=24h job/amb-hil-campaign
#   kubectl apply -f deploy/k8s/merge-job.yaml
#
# The image is deploy/Dockerfile's (push it where the cluster pulls from and set `image`).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: amb-hil-results
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: amb-hil-campaign
  labels:
    app: amb-hil
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  # A failing run is a result (the merge reports it), not a pod failure: only errors fail
  # a pod, and a shard is deterministic, so a retry would fail the same way.
  backoffLimitPerIndex: 0
  template:
    metadata:
      labels:
        app: amb-hil
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: amb-hil:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: JOB_COMPLETIONS
              value: "4"
          command: ["/bin/sh", "-c"]
          args:
            - exec hil campaign scenarios/campaigns/faults_all.toml -j 2 --allow-failures --out /results/shard-$JOB_COMPLETION_INDEX
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: amb-hil-results

# Counterfactual labelling as a Kubernetes Indexed Job: pod i labels units i, i+16, ... into a
# shared volume (dillo reads JOB_COMPLETION_INDEX; Kubernetes has no variable for the number of
# completions, so it is passed as --shard-count and must equal `completions`).
#   kubectl apply -f scripts/jobs/counterfactual-k8s.yaml
# The image is any build of this repository with `make build` done and the shared folder mounted
# at /data; afterwards `dillo counterfactual train-critic --groups /data/train-42 ...` reads it.
apiVersion: batch/v1
kind: Job
metadata:
  name: dillo-label
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimit: 32
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: label
          image: dillo:latest
          workingDir: /dillo
          resources:
            requests: {cpu: "2", memory: 2Gi}
          command:
            - target/release/dillo
            - counterfactual
            - label
            - --task=drawer-open-v3
            - --policy=shipped/drawer-open-v3/policy
            - --episodes=1600
            - --episodes-per-unit=5
            - --finishes=2
            - --horizon=250
            - --stride=3
            - --variant-seed=42
            - --workers=2
            - --shard-count=16
            - --no-progress
            - --out=/data/train-42
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: dillo-data}

# Step 2: the stage as an Indexed Job, shard I of N per pod (I = the pod's completion index, which
# Kubernetes puts in JOB_COMPLETION_INDEX). completions, parallelism and the N in --shard agree.
# The last shard to finish publishes the union of all shards; merge-job.yaml makes sure.
apiVersion: batch/v1
kind: Job
metadata:
  name: disprcnn-fit-shapes
  labels: {app: disprcnn}
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 2  # a killed shard reruns only its own unfinished chunks
  maxFailedIndexes: 0
  template:
    metadata:
      labels: {app: disprcnn}
    spec:
      restartPolicy: Never
      containers:
        - name: disprcnn
          image: disprcnn:latest
          workingDir: /opt/disprcnn
          command: [/bin/sh, -c]
          args:
            - >-
              exec .venv/bin/disprcnn fit-shapes --profile kitti --artifacts /store
              --set dataset.root=/data/kitti --shard "${JOB_COMPLETION_INDEX}/8" --workers 4
          resources:
            requests: {cpu: "4", memory: 16Gi}
          volumeMounts:
            - {name: store, mountPath: /store}
            - {name: kitti, mountPath: /data/kitti, readOnly: true}
      volumes:
        - name: store
          persistentVolumeClaim: {claimName: disprcnn-store}
        - name: kitti
          persistentVolumeClaim: {claimName: kitti-object, readOnly: true}

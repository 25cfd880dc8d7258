# Step 3: publish the union of the finished shards (up to date at once if the last shard did).
apiVersion: batch/v1
kind: Job
metadata:
  name: disprcnn-fit-shapes-merge
  labels: {app: disprcnn}
spec:
  backoffLimit: 2
  template:
    metadata:
      labels: {app: disprcnn}
    spec:
      restartPolicy: Never
      containers:
        - name: disprcnn
          image: disprcnn:latest
          workingDir: /opt/disprcnn
          command: [.venv/bin/disprcnn, fit-shapes, --profile, kitti, --artifacts, /store,
                    --set, dataset.root=/data/kitti, --merge]
          resources:
            requests: {cpu: "1", memory: 4Gi}
          volumeMounts:
            - {name: store, mountPath: /store}
            - {name: kitti, mountPath: /data/kitti, readOnly: true}
      volumes:
        - name: store
          persistentVolumeClaim: {claimName: disprcnn-store}
        - name: kitti
          persistentVolumeClaim: {claimName: kitti-object, readOnly: true}

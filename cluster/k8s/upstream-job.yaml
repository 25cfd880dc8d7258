# Step 1 of a sharded stage: build whatever the stage needs, once (shards never build upstream
# stages). kubectl apply -f upstream-job.yaml && kubectl wait --for=condition=complete job/disprcnn-upstream
apiVersion: batch/v1
kind: Job
metadata:
  name: disprcnn-upstream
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
          image: disprcnn:latest  # an image with the repository at /opt/disprcnn and its .venv built
          workingDir: /opt/disprcnn
          command: [.venv/bin/disprcnn, upstream, fit-shapes, --profile, kitti, --artifacts, /store,
                    --set, dataset.root=/data/kitti, --workers, "4"]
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

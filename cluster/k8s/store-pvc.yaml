# The artifact store every pod of the jobs below mounts at /store: shared, read-write by many.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: disprcnn-store
  labels: {app: disprcnn}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 500Gi

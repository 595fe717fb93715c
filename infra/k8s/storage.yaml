# What the acot manifests share: a ReadWriteMany volume every Ray pod mounts at /shared (datasets, run
# directories, checkpoints, frame caches, sweep studies), and the secret with the MLflow tracking URI and the Ray
# auth token. Create the secret from your values (never commit them):
#   kubectl create secret generic acot \
#     --from-literal=mlflow-tracking-uri=http://mlflow.mlflow.svc:5000 \
#     --from-literal=ray-auth-token="$(ray get-auth-token --generate)"
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: acot-shared
  labels: {app.kubernetes.io/part-of: acot}
spec:
  accessModes: [ReadWriteMany]      # EFS / Filestore / CephFS / NFS: every node reads and writes the same files
  storageClassName: efs-sc          # your RWX storage class
  resources:
    requests: {storage: 1Ti}

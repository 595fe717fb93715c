# The tracking server on Kubernetes: PostgreSQL (a StatefulSet; point MLFLOW_BACKEND at a managed database
# instead if you have one) and MLflow serving artifacts from an S3 bucket. Create the secret first:
#   kubectl create namespace mlflow
#   kubectl -n mlflow create secret generic mlflow \
#     --from-literal=postgres-password=<pw> --from-literal=aws-access-key-id=<id> \
#     --from-literal=aws-secret-access-key=<key> --from-literal=artifacts=s3://<bucket>/mlflow
#   kubectl apply -f infra/mlflow/k8s.yaml
# In-cluster clients (the acot Ray pods: the `acot` secret's mlflow-tracking-uri) use
# http://mlflow.mlflow.svc:5000; from a laptop, `kubectl -n mlflow port-forward svc/mlflow 5000:5000`.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mlflow-postgres
  namespace: mlflow
spec:
  serviceName: mlflow-postgres
  replicas: 1
  selector:
    matchLabels: {app: mlflow-postgres}
  template:
    metadata:
      labels: {app: mlflow-postgres}
    spec:
      containers:
        - name: postgres
          image: postgres:17
          env:
            - {name: POSTGRES_USER, value: mlflow}
            - {name: POSTGRES_DB, value: mlflow}
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: mlflow, key: postgres-password}}
          ports:
            - {containerPort: 5432, name: postgres}
          readinessProbe:
            exec: {command: ["pg_isready", "-U", "mlflow", "-d", "mlflow"]}
            periodSeconds: 5
          volumeMounts:
            - {name: data, mountPath: /var/lib/postgresql/data}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 50Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow-postgres
  namespace: mlflow
spec:
  selector: {app: mlflow-postgres}
  ports:
    - {port: 5432, targetPort: postgres}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlflow
  namespace: mlflow
spec:
  replicas: 1
  selector:
    matchLabels: {app: mlflow}
  template:
    metadata:
      labels: {app: mlflow}
    spec:
      containers:
        - name: mlflow
          image: ghcr.io/mlflow/mlflow:v3.18.0
          command: ["sh", "-c"]
          args:
            - >-
              pip install --no-cache-dir psycopg2-binary==2.9.11 boto3==1.40.55 &&
              exec mlflow server --host 0.0.0.0 --port 5000 --workers 4
              --backend-store-uri "postgresql://mlflow:${POSTGRES_PASSWORD}@mlflow-postgres:5432/mlflow"
              --artifacts-destination "${MLFLOW_ARTIFACTS}" --serve-artifacts
              --allowed-hosts "mlflow,mlflow.mlflow.svc,mlflow.mlflow.svc:5000,localhost:5000,127.0.0.1:5000"
          env:
            - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: mlflow, key: postgres-password}}
            - name: MLFLOW_ARTIFACTS
              valueFrom: {secretKeyRef: {name: mlflow, key: artifacts}}
            - name: AWS_ACCESS_KEY_ID
              valueFrom: {secretKeyRef: {name: mlflow, key: aws-access-key-id}}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: mlflow, key: aws-secret-access-key}}
          ports:
            - {containerPort: 5000, name: http}
          readinessProbe:
            httpGet: {path: /health, port: http}
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow
  namespace: mlflow
spec:
  selector: {app: mlflow}
  ports:
    - {port: 5000, targetPort: http}

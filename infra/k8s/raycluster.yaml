# A Ray cluster for interactive use: `kubectl apply -f infra/k8s/storage.yaml -f infra/k8s/raycluster.yaml`, then
#   kubectl port-forward svc/acot-head-svc 8265:8265
#   acot submit --address http://127.0.0.1:8265 -- train benchmark=libero dataset=/shared/data/lerobot/libero \
#     stats=/shared/data/stats/libero.json output=/shared/runs/libero
# A CPU head (drivers, no training) and an autoscaled GPU worker group; the image is infra/docker/Dockerfile.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: acot
  labels: {app.kubernetes.io/part-of: acot}
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"                   # drivers only: training slots are on the GPU workers
    template:
      spec:
        containers:
          - name: ray-head
            image: registry.example.com/acot:latest
            env:
              - {name: RAY_AUTH_MODE, value: token}
              - name: RAY_AUTH_TOKEN
                valueFrom: {secretKeyRef: {name: acot, key: ray-auth-token}}
              - name: MLFLOW_TRACKING_URI
                valueFrom: {secretKeyRef: {name: acot, key: mlflow-tracking-uri}}
              - {name: HF_HUB_OFFLINE, value: "1"}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            volumeMounts:
              - {name: shared, mountPath: /shared}
        volumes:
          - name: shared
            persistentVolumeClaim: {claimName: acot-shared}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: registry.example.com/acot:latest
              env:
                - {name: RAY_AUTH_MODE, value: token}
                - name: RAY_AUTH_TOKEN
                  valueFrom: {secretKeyRef: {name: acot, key: ray-auth-token}}
                - name: MLFLOW_TRACKING_URI
                  valueFrom: {secretKeyRef: {name: acot, key: mlflow-tracking-uri}}
                - {name: HF_HUB_OFFLINE, value: "1"}
              resources:
                requests: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
              volumeMounts:
                - {name: shared, mountPath: /shared}
                - {name: dshm, mountPath: /dev/shm}   # NCCL and the DataLoader workers need more than 64 MiB
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: acot-shared}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 16Gi}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}

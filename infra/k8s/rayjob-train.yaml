# A training as a KubeRay RayJob: the operator starts a Ray cluster from rayClusterSpec, runs the entrypoint
# on it (the code is baked into the image, infra/docker/Dockerfile: a RayJob cannot upload a local working
# directory), and deletes the cluster after the job (shutdownAfterJobFinishes + ttlSecondsAfterFinished).
#   kubectl apply -f infra/k8s/storage.yaml -f infra/k8s/rayjob-train.yaml
#   kubectl logs -f job/acot-train      # the submitter's log streams the job's
# The dataset and its statistics must already be on the shared volume (e.g. `dvc pull` in a pod, or rsync).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: acot-train
  labels: {app.kubernetes.io/part-of: acot}
spec:
  entrypoint: >-
    acot train benchmark=libero ray.address=auto ray.use_gpu=true ray.num_workers=4
    model.init=/shared/checkpoints/pi05_base dataset=/shared/data/lerobot/libero
    stats=/shared/data/stats/libero.json output=/shared/runs/libero
  runtimeEnvYAML: |
    env_vars:
      HF_HUB_OFFLINE: "1"
      RAY_ENABLE_UV_RUN_RUNTIME_ENV: "0"
  entrypointNumCpus: 0                # the driver takes no training slot
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600       # keep the finished cluster an hour for its logs
  activeDeadlineSeconds: 259200       # 72 h
  backoffLimit: 0                     # a failed job stays failed: rerunning resumes from /shared/runs/libero
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: registry.example.com/acot:latest
          env:
            - name: RAY_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: acot, key: ray-auth-token}}
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "0"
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
        replicas: 4
        minReplicas: 4
        maxReplicas: 4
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
                resources:
                  requests: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: shared, mountPath: /shared}
                  - {name: dshm, mountPath: /dev/shm}
            volumes:
              - name: shared
                persistentVolumeClaim: {claimName: acot-shared}
              - name: dshm
                emptyDir: {medium: Memory, sizeLimit: 16Gi}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}

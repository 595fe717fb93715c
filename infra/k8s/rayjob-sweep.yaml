# A sweep as a KubeRay RayJob (see rayjob-train.yaml for the lifecycle): the driver runs on the head, each
# trial's training takes one GPU worker, up to sweep.parallel at once. The study lives in PostgreSQL (trials
# report from several nodes: a journal file on the shared volume is not safe for that); its URL comes from the
# secret as OPTUNA_STORAGE and reaches the config through Hydra's oc.env resolver. Resubmitting the same RayJob
# resumes the study.
#   kubectl create secret generic acot-optuna --from-literal=storage=postgresql://optuna:<pw>@postgres/optuna
#   kubectl apply -f infra/k8s/rayjob-sweep.yaml
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: acot-sweep
  labels: {app.kubernetes.io/part-of: acot}
spec:
  entrypoint: >-
    acot sweep benchmark=libero sweep=kv_ratio sweep.parallel=4 sweep.dir=/shared/sweeps
    'sweep.storage=${oc.env:OPTUNA_STORAGE}' ray.address=auto ray.use_gpu=true ray.num_workers=1
    model.init=/shared/checkpoints/pi05_base dataset=/shared/data/lerobot/libero
    stats=/shared/data/stats/libero.json rollout.episodes=50
  runtimeEnvYAML: |
    env_vars:
      HF_HUB_OFFLINE: "1"
      RAY_ENABLE_UV_RUN_RUNTIME_ENV: "0"
  entrypointNumCpus: 0                # the driver takes no training slot
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600       # keep the finished cluster an hour for its logs
  activeDeadlineSeconds: 604800       # a week
  backoffLimit: 1                     # a lost head: submitted again, the sweep resumes its study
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
                - name: OPTUNA_STORAGE
                  valueFrom: {secretKeyRef: {name: acot-optuna, key: storage}}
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
        minReplicas: 0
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

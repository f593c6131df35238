# The learner as a RayJob on the RayCluster of raycluster.yaml (clusterSelector: the cluster
# outlives the job, so several runs can use it one after another). KubeRay's submitter Job runs
# `ray job submit --entrypoint-num-cpus ... --entrypoint-resources ... -- <entrypoint>` - the
# same submission as docker-compose.yml's learner-job service (tests/deploy checks they agree).
#
# One RayJob per run: change metadata.name, --run-id and --run-dir together.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: trulyppo-hopper-truly-ppo
  labels:
    app.kubernetes.io/name: trulyppo
spec:
  clusterSelector:
    ray.io/cluster: trulyppo
  submissionMode: K8sJobMode
  entrypoint: >-
    trulyppo train
    --env=Hopper-v5
    --surrogate=truly-ppo
    --total-steps=1000000
    --actors=2
    --mode=sync
    --seed=0
    --run-id=hopper-truly-ppo
    --run-dir=/data/runs/hopper-truly-ppo
    --ray-address=auto
    --zenoh-connect=tcp/trulyppo-zenoh:7447
    --metrics-host=0.0.0.0
    --metrics-port=9464
    --no-progress
  # the driver goes to the learner pod (the only one with `learner`) and reserves its CPU
  entrypointNumCpus: 1
  entrypointResources: '{"learner": 1}'
  submitterConfig:
    backoffLimit: 0
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: ray-job-submitter
          image: registry.example.com/trulyppo:0.1.0
          env:
            # the job API of a token-auth cluster refuses anonymous submissions
            - name: RAY_AUTH_MODE
              value: token
            - name: RAY_AUTH_TOKEN
              valueFrom: { secretKeyRef: { name: trulyppo-ray-token, key: auth_token } }
          resources:
            requests: { cpu: 100m, memory: 256Mi }
            limits: { cpu: 500m, memory: 512Mi }
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]

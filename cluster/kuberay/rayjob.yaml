# A RayJob (KubeRay >= 1.6.0): KubeRay starts a cluster, submits
# `rllib train file tuned_examples/plunder_dve.yaml` to it once it is ready,
# and deletes the cluster after the job ends. cluster/README.md ("KubeRay")
# has the steps: create the token Secret first, then
#
#   kubectl apply -f cluster/kuberay/networkpolicy.yaml   # before the job
#   kubectl apply -f cluster/kuberay/rayjob.yaml
#   kubectl get rayjob dve-rllib-plunder-dve     # JOB STATUS, DEPLOYMENT STATUS
#   kubectl logs -f job/dve-rllib-plunder-dve    # the training's output
#
# rayClusterSpec is the spec of cluster/kuberay/raycluster.yaml (a test keeps
# them equal); the image is built from cluster/Dockerfile.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dve-rllib-results
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 100Gi
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: dve-rllib-plunder-dve
spec:
  # --ray-address auto: the driver joins this cluster (it runs on the head)
  # instead of starting a local Ray. num_gpus_per_learner 1: each of the 4
  # learners of plunder_dve.yaml gets a GPU. --storage-path: the shared
  # volume every pod mounts, where results and checkpoints stay after the
  # cluster is gone.
  entrypoint: >-
    rllib train file tuned_examples/plunder_dve.yaml
    --ray-address auto
    --storage-path /mnt/results
    --config '{"num_gpus_per_learner": 1}'
  # The repository's copy in the image, so that the entrypoint's relative
  # path resolves; the submitter (same image) uploads it with the job.
  runtimeEnvYAML: |
    working_dir: /home/ray/dve_rllib
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  # The pod that runs `ray job submit` (KubeRay fills in the command) needs
  # the token like every other Ray client.
  submitterPodTemplate:
    metadata:
      # Admitted to the dashboard by cluster/kuberay/networkpolicy.yaml.
      labels:
        app.kubernetes.io/part-of: dve-rllib
        app.kubernetes.io/component: ray-job-submitter
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: registry.example.com/dve_rllib:0.1.0-cu128
          env:
            - name: RAY_AUTH_MODE
              value: token
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: dve-rllib-ray-auth
                  key: auth_token
          resources:
            requests:
              cpu: "500m"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
  rayClusterSpec:
    rayVersion: "2.60.1"
    # Token authentication. With authOptions the operator itself sends the
    # token (RayJob status, health checks) and gives it to the containers it
    # adds (autoscaler, job submitter); secretName makes it use our Secret
    # instead of generating one. The env entries below set the same on the
    # containers written here, so they have it whatever the operator adds.
    authOptions:
      mode: token
      secretName: dve-rllib-ray-auth
    enableInTreeAutoscaling: true
    autoscalerOptions:
      upscalingMode: Default
      idleTimeoutSeconds: 600
      env:
        - name: RAY_AUTH_MODE
          value: token
        - name: RAY_AUTH_TOKEN
          valueFrom:
            secretKeyRef:
              name: dve-rllib-ray-auth
              key: auth_token
    headGroupSpec:
      # In-cluster only: the operator and the job submitter reach the head
      # here; people reach it with `kubectl port-forward`, never a public
      # address (no LoadBalancer, NodePort or Ingress).
      serviceType: ClusterIP
      rayStartParams:
        # The head runs Ray's control processes and the Tune driver, no
        # tasks: losing it ends the cluster.
        num-cpus: "0"
        # Not 127.0.0.1 here: the KubeRay operator polls the job's status (and in
        # HTTPMode submits it) through the head Service at :8265, and the
        # submitter pod runs `ray job submit --address http://<head-svc>:8265`,
        # both from other pods. cluster/kuberay/networkpolicy.yaml admits the
        # dashboard port only from the operator, the submitter and Ray's own pods;
        # the raycluster.yaml copy says 127.0.0.1 (the one difference the test allows).
        dashboard-host: "0.0.0.0"
      template:
        metadata:
          # What cluster/kuberay/networkpolicy.yaml admits to the dashboard.
          labels:
            app.kubernetes.io/part-of: dve-rllib
        spec:
          # Volumes' files belong to group `users` (gid 100), the group of the
          # image's user `ray` (uid 1000): it reads the checkpoint key's Secret.
          securityContext:
            fsGroup: 100
            fsGroupChangePolicy: OnRootMismatch
          containers:
            - name: ray-head
              image: registry.example.com/dve_rllib:0.1.0-cu128
              env:
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: dve-rllib-ray-auth
                      key: auth_token
                - name: RAY_USAGE_STATS_ENABLED
                  value: "0"
                # The checkpoint key, from the Secret mounted below.
                - name: DVE_CHECKPOINT_KEY_PATH
                  value: /etc/dve_rllib/checkpoint_key
              ports:
                - containerPort: 6379
                  name: gcs-server
                - containerPort: 8265
                  name: dashboard
                - containerPort: 10001
                  name: client
              resources:
                requests:
                  cpu: "4"
                  memory: 16Gi
                limits:
                  cpu: "4"
                  memory: 16Gi
              volumeMounts:
                - name: results
                  mountPath: /mnt/results
                - name: dshm
                  mountPath: /dev/shm
                - name: checkpoint-key
                  mountPath: /etc/dve_rllib
                  readOnly: true
          volumes:
            - name: results
              persistentVolumeClaim:
                claimName: dve-rllib-results
            # Ray's object store lives in /dev/shm; a container's default is 64 MiB.
            - name: dshm
              emptyDir:
                medium: Memory
            # The key that signs and verifies checkpoints, the same in every pod
            # (cluster/README.md, "Checkpoint key"): read-only, mode 0400, to which
            # the pod's fsGroup adds read for group `users`, the image's user's group.
            - name: checkpoint-key
              secret:
                secretName: dve-rllib-checkpoint-key
                defaultMode: 0400
    workerGroupSpecs:
      # The learners: one pod holds all 4 GPUs of a trial (NCCL within one
      # machine). num-cpus 0: learners reserve no CPU when they have a GPU, so
      # env runners go to the CPU group.
      - groupName: gpu-learners
        replicas: 1
        minReplicas: 0
        maxReplicas: 2
        rayStartParams:
          num-cpus: "0"
        template:
          metadata:
            labels:
              app.kubernetes.io/part-of: dve-rllib
          spec:
            # Volumes' files belong to group `users` (gid 100), the group of the
            # image's user `ray` (uid 1000): it reads the checkpoint key's Secret.
            securityContext:
              fsGroup: 100
              fsGroupChangePolicy: OnRootMismatch
            # GPU node pools are usually tainted so that only GPU pods land there.
            tolerations:
              - key: nvidia.com/gpu
                operator: Exists
                effect: NoSchedule
            containers:
              - name: ray-worker
                image: registry.example.com/dve_rllib:0.1.0-cu128
                env:
                  - name: RAY_AUTH_MODE
                    value: token
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef:
                        name: dve-rllib-ray-auth
                        key: auth_token
                  - name: RAY_USAGE_STATS_ENABLED
                    value: "0"
                  # The checkpoint key, from the Secret mounted below.
                  - name: DVE_CHECKPOINT_KEY_PATH
                    value: /etc/dve_rllib/checkpoint_key
                resources:
                  requests:
                    cpu: "8"
                    memory: 64Gi
                    nvidia.com/gpu: "4"
                  limits:
                    cpu: "8"
                    memory: 64Gi
                    nvidia.com/gpu: "4"
                volumeMounts:
                  - name: results
                    mountPath: /mnt/results
                  - name: dshm
                    mountPath: /dev/shm
                  - name: checkpoint-key
                    mountPath: /etc/dve_rllib
                    readOnly: true
            volumes:
              - name: results
                persistentVolumeClaim:
                  claimName: dve-rllib-results
              - name: dshm
                emptyDir:
                  medium: Memory
              # The key that signs and verifies checkpoints, the same in every pod
              # (cluster/README.md, "Checkpoint key"): read-only, mode 0400, to which
              # the pod's fsGroup adds read for group `users`, the image's user's group.
              - name: checkpoint-key
                secret:
                  secretName: dve-rllib-checkpoint-key
                  defaultMode: 0400
      # Env runners (ProcGen is CPU only) and each trial's main process; one
      # pod of 8 CPUs fits a plunder_dve trial: 1 + 4 + 1 evaluation runner.
      - groupName: cpu-env-runners
        replicas: 1
        minReplicas: 0
        maxReplicas: 4
        rayStartParams: {}
        template:
          metadata:
            labels:
              app.kubernetes.io/part-of: dve-rllib
          spec:
            # Volumes' files belong to group `users` (gid 100), the group of the
            # image's user `ray` (uid 1000): it reads the checkpoint key's Secret.
            securityContext:
              fsGroup: 100
              fsGroupChangePolicy: OnRootMismatch
            containers:
              - name: ray-worker
                image: registry.example.com/dve_rllib:0.1.0-cu128
                env:
                  - name: RAY_AUTH_MODE
                    value: token
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef:
                        name: dve-rllib-ray-auth
                        key: auth_token
                  - name: RAY_USAGE_STATS_ENABLED
                    value: "0"
                  # The checkpoint key, from the Secret mounted below.
                  - name: DVE_CHECKPOINT_KEY_PATH
                    value: /etc/dve_rllib/checkpoint_key
                resources:
                  requests:
                    cpu: "8"
                    memory: 32Gi
                  limits:
                    cpu: "8"
                    memory: 32Gi
                volumeMounts:
                  - name: results
                    mountPath: /mnt/results
                  - name: dshm
                    mountPath: /dev/shm
                  - name: checkpoint-key
                    mountPath: /etc/dve_rllib
                    readOnly: true
            volumes:
              - name: results
                persistentVolumeClaim:
                  claimName: dve-rllib-results
              - name: dshm
                emptyDir:
                  medium: Memory
              # The key that signs and verifies checkpoints, the same in every pod
              # (cluster/README.md, "Checkpoint key"): read-only, mode 0400, to which
              # the pod's fsGroup adds read for group `users`, the image's user's group.
              - name: checkpoint-key
                secret:
                  secretName: dve-rllib-checkpoint-key
                  defaultMode: 0400

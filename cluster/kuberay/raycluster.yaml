# A long-lived RayCluster (KubeRay >= 1.6.0) for the paper's setting, e.g.
# tuned_examples/plunder_dve.yaml: a CPU head, a GPU group for the 4
# data-parallel learners and a CPU group for the env runners, scaled by the
# Ray autoscaler between minReplicas and maxReplicas. cluster/README.md
# ("KubeRay") has the steps: create the token Secret first, then
#
#   kubectl apply -f cluster/kuberay/raycluster.yaml
#   kubectl port-forward service/dve-rllib-head-svc 8265:8265   # dashboard, jobs
#
# The image is built from cluster/Dockerfile; replace registry.example.com
# with your registry. cluster/kuberay/rayjob.yaml carries the same cluster
# spec (a test keeps them equal).
#
# Results and checkpoints: Tune writes them to --storage-path, which every
# node must reach; this claim needs a ReadWriteMany storage class (EFS on
# EKS, Filestore on GKE, NFS). Or drop it and train with
# --storage-path s3://BUCKET/PREFIX (or gs://).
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
kind: RayCluster
metadata:
  name: dve-rllib
spec:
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
      # The dashboard (and its job API) on the head's loopback only: nothing
      # outside this pod needs it for a RayCluster (KubeRay's probes for Ray
      # >= 2.53 ask the dashboard agent, port 52365, not the dashboard; the
      # autoscaler is a sidecar here; `kubectl port-forward` connects inside
      # the pod). KubeRay's own default is 0.0.0.0, every pod interface
      # (cluster/README.md, "What the KubeRay operator adds").
      dashboard-host: "127.0.0.1"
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

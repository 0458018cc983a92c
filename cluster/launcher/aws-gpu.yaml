# Ray cluster launcher config (AWS) for the paper's setting, e.g.
# tuned_examples/plunder_dve.yaml: 4 data-parallel learners on 4 GPUs, 4 env
# runners and 1 evaluation env runner on CPUs. Run from the repository root
# (the repo is synced from "."); cluster/README.md, "Ray cluster launcher
# (AWS)", has the steps:
#
#   ray get-auth-token --generate          # once: ~/.ray/auth_token
#   ray up cluster/launcher/aws-gpu.yaml
#   ray exec cluster/launcher/aws-gpu.yaml --tmux \
#     'cd ~/dve_rllib && rllib train file tuned_examples/plunder_dve.yaml --ray-address auto --config "{\"num_gpus_per_learner\": 1}" --storage-path s3://YOUR_BUCKET/dve_rllib'
#   ray dashboard cluster/launcher/aws-gpu.yaml   # SSH tunnel to localhost:8265
#   ray down cluster/launcher/aws-gpu.yaml
#
# Checked against Ray's own schema by tests/cluster/test_cluster_configs.py.
cluster_name: dve-rllib

# The sum over node types; the autoscaler never goes past it.
max_workers: 6
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  # Stopped nodes keep their disk (and cost storage); terminate instead.
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

# Every command runs in this container. The image is the base of
# cluster/Dockerfile; setup_commands below install the same two things the
# Dockerfile does. To start nodes faster, build cluster/Dockerfile, push it to a
# registry the nodes can pull from (e.g. ECR) and put its name here: the setup
# commands then find everything installed and only re-install the synced repo.
docker:
  image: rayproject/ray:2.60.1-py311-gpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536

head_node_type: head

available_node_types:
  # Runs Ray's control processes (GCS, autoscaler, dashboard) and the
  # `rllib train` driver, no tasks: CPU 0 keeps trials off the node whose loss
  # ends the whole cluster.
  head:
    resources: {"CPU": 0}
    node_config:
      InstanceType: m5.2xlarge
      # Ray picks its default Deep Learning AMI for the region when ImageId is
      # unset; for CUDA 12.8 wheels the GPU nodes need an NVIDIA driver >= 570,
      # so set a current "Deep Learning Base OSS Nvidia Driver GPU AMI (Ubuntu
      # 22.04)" id for the region here and in the other node types.
      # ImageId: ami-...
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
  # The learners: one node holds all 4 (NCCL between GPUs of one machine,
  # no gradient traffic over the network). g5.12xlarge: 4 x A10G, 48 vCPUs.
  # CPU 0: learners reserve no CPU when they have a GPU (RLlib's
  # num_cpus_per_learner "auto"), so env runners go to the CPU nodes; give
  # it e.g. CPU 44 instead to let env runners share it and save a node.
  gpu_learner:
    min_workers: 0
    max_workers: 2
    resources: {"CPU": 0, "GPU": 4}
    node_config:
      InstanceType: g5.12xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
  # Env runners (ProcGen is CPU only) and each trial's main process. One
  # c5.4xlarge fits a plunder_dve trial: 1 + 4 + 1 CPUs.
  cpu_env_runner:
    min_workers: 0
    max_workers: 4
    resources: {"CPU": 16}
    node_config:
      InstanceType: c5.4xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100

# The repository (the code every node runs), the cluster's token and the
# checkpoint key. Ray reads the token from ~/.ray/auth_token; dve_rllib signs
# and verifies checkpoints with the key at its default path (no
# DVE_CHECKPOINT_KEY_PATH), and a trial runs on a worker, so every node needs
# the same key (cluster/README.md, "Checkpoint key"). `ray up` copies both
# files from this machine to the head, and the head copies them to every
# worker it starts; both must exist here first.
file_mounts:
  "~/dve_rllib": "."
  "~/.ray/auth_token": "~/.ray/auth_token"
  "~/.config/dve_rllib/checkpoint_key": "~/.config/dve_rllib/checkpoint_key"

rsync_exclude:
  - "**/.git"
  - "**/.git/**"
rsync_filter:
  - ".gitignore"

initialization_commands: []

setup_commands:
  # The key is a secret like the token: owner-only, whatever mode the copy got.
  - chmod 700 ~/.config/dve_rllib && chmod 600 ~/.config/dve_rllib/checkpoint_key
  # `ray exec` and `ray attach` shells (drivers) use the token too.
  - grep -q 'RAY_AUTH_MODE=token' ~/.bashrc || echo 'export RAY_AUTH_MODE=token' >> ~/.bashrc
  # The install commands of cluster/README.md ("Installing"), run in the repo.
  - cd ~/dve_rllib && pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128 && pip install -e .

# The head's autoscaler starts and stops EC2 nodes through boto3.
head_setup_commands:
  - pip install 'boto3>=1.4.8'
worker_setup_commands: []

# RAY_AUTH_MODE=token on every Ray process; the dashboard listens on the
# head's loopback only (reach it with `ray dashboard`, an SSH tunnel).
head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=$HOME/.ray/auth_token
    ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml
    --dashboard-host=127.0.0.1 --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536;
    RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=$HOME/.ray/auth_token
    ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --disable-usage-stats

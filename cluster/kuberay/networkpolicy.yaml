# The dashboard of a RayJob's head kept inside: apply it with
# cluster/kuberay/rayjob.yaml, in the same namespace, before the job.
#
#   kubectl apply -f cluster/kuberay/networkpolicy.yaml
#
# rayjob.yaml's head binds the dashboard to 0.0.0.0, because the KubeRay
# operator (job status; in HTTPMode the submission) and the submitter pod
# (`ray job submit`) reach its job API through the head Service from other
# pods. This policy admits the dashboard port, 8265, only from
#   - Ray's own pods and the submitter pod: the pod templates of
#     rayjob.yaml label them app.kubernetes.io/part-of: dve-rllib;
#   - the KubeRay operator, in any namespace: the pods its Helm chart labels
#     app.kubernetes.io/name: kuberay-operator (change the label if you
#     installed the operator another way).
# Every other port of the head stays open to any pod, as without a policy:
# the workers join through GCS (6379) and Ray's other ports, which token
# authentication guards. `kubectl port-forward` connects inside the pod and
# is not affected. The policy needs a CNI that enforces NetworkPolicy (Calico,
# Cilium, the GKE/EKS network policy options) and Kubernetes >= 1.25 (endPort).
# It selects every dve-rllib head in the namespace; the RayCluster's head
# (raycluster.yaml) binds its dashboard to 127.0.0.1 and is unaffected by it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dve-rllib-dashboard
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: dve-rllib
      ray.io/node-type: head
  policyTypes: ["Ingress"]
  ingress:
    - ports:
        - protocol: TCP
          port: 8265
      from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: dve-rllib
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              app.kubernetes.io/name: kuberay-operator
    # All the other ports, from anywhere (a NetworkPolicy that selects a pod
    # refuses what no rule admits).
    - ports:
        - protocol: TCP
          port: 1
          endPort: 8264
        - protocol: TCP
          port: 8266
          endPort: 65535
        - protocol: UDP
          port: 1
          endPort: 65535

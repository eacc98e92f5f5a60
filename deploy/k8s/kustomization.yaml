# pwm on Kubernetes: `kubectl apply -k deploy/k8s` once the Secret exists (docs/kubernetes.md).
# The Secret is not generated here: secret.example.yaml lists its keys, and a checked-in value would be a guessable
# API key on every cluster that applied it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: pwm
labels:
  - pairs:
      app.kubernetes.io/part-of: pwm
resources:
  - namespace.yaml
  - configmap.yaml
  - migrate-job.yaml
  - api.yaml
  - worker.yaml
# The image built from docker/Dockerfile, pushed where the cluster pulls from:
#   kustomize edit set image pwm=registry.example.com/pwm:1.2.3
images:
  - name: pwm
    newTag: cpu

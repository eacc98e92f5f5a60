# The keys the pods read from the Secret pwm-secrets (envFrom). Not applied by kustomization.yaml: create it with
# your own values, for example
#   kubectl -n pwm create secret generic pwm-secrets --from-literal=PWM_API_KEY="$(openssl rand -hex 24)" \
#     --from-literal=PWM_DATABASE_URL=postgresql+psycopg://pwm:...@postgres:5432/pwm \
#     --from-literal=PWM_STORAGE__ACCESS_KEY_ID=... --from-literal=PWM_STORAGE__SECRET_ACCESS_KEY=...
# or fill this file in and `kubectl apply -f` it (then keep it out of version control).
apiVersion: v1
kind: Secret
metadata:
  name: pwm-secrets
  namespace: pwm
type: Opaque
stringData:
  # The key mutating API calls need (header X-API-Key); without one `pwm serve` on 0.0.0.0 refuses to start.
  PWM_API_KEY: replace-with-a-random-key
  # The URL holds the database password, so it lives here and not in the ConfigMap.
  PWM_DATABASE_URL: postgresql+psycopg://pwm:replace-with-the-password@postgres:5432/pwm
  PWM_STORAGE__ACCESS_KEY_ID: replace-with-the-access-key-id
  PWM_STORAGE__SECRET_ACCESS_KEY: replace-with-the-secret-access-key

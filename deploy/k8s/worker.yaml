# `pwm worker`: claims ingestion, pseudo-GT, fine-tuning and evaluation jobs from the PostgreSQL queue under
# renewed leases. Scale with `kubectl -n pwm scale deployment/pwm-worker --replicas=N`; a pod that dies mid-job
# loses nothing: its lease expires and another worker resumes the job.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pwm-worker
  labels:
    app.kubernetes.io/name: pwm
    app.kubernetes.io/component: worker
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pwm
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pwm
        app.kubernetes.io/component: worker
    spec:
      enableServiceLinks: false  # see api.yaml
      # On SIGTERM the worker puts its running job back on the queue at its next progress step.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: worker
          image: pwm
          command: ["pwm", "worker"]
          envFrom:
            - configMapRef:
                name: pwm-config
            - secretRef:
                name: pwm-secrets
          # No HTTP in this container: the worker's own check reads its heartbeat file, touched every poll and
          # every job heartbeat, and fails once it is older than scheduler.lease_s.
          startupProbe:
            exec:
              command: ["pwm", "worker", "--check"]
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 30
          livenessProbe:
            exec:
              command: ["pwm", "worker", "--check"]
            periodSeconds: 15
            timeoutSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scratch
              mountPath: /var/lib/pwm
      volumes:
        # Scratch only: a log being converted and ingested, training caches. Everything kept is in the bucket.
        - name: scratch
          emptyDir:
            sizeLimit: 50Gi

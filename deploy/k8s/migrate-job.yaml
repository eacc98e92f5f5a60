# The schema, migrated once per apply. `pwm serve` and `pwm worker` migrate on start too, serialised by a
# PostgreSQL advisory lock, so nothing has to wait for this Job; it makes the step explicit (and its failure
# visible) before several pods start. A finished Job is removed after 10 minutes, so the next apply runs it again
# (a Job's pod template cannot be changed in place).
apiVersion: batch/v1
kind: Job
metadata:
  name: pwm-db-upgrade
  labels:
    app.kubernetes.io/name: pwm
    app.kubernetes.io/component: migrate
spec:
  backoffLimit: 6
  ttlSecondsAfterFinished: 600
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pwm
        app.kubernetes.io/component: migrate
    spec:
      restartPolicy: OnFailure
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: migrate
          image: pwm
          command: ["pwm", "db", "upgrade"]
          envFrom:
            - configMapRef:
                name: pwm-config
            - secretRef:
                name: pwm-secrets
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scratch
              mountPath: /var/lib/pwm
      volumes:
        - name: scratch
          emptyDir: {}

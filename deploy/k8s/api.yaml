# `pwm serve`, 2 replicas behind one Service. The replicas share nothing but PostgreSQL and the bucket: a model
# promoted by any worker is loaded by each replica from the bucket within api.model_poll_s.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pwm-api
  labels:
    app.kubernetes.io/name: pwm
    app.kubernetes.io/component: api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: pwm
      app.kubernetes.io/component: api
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0  # a new replica is ready (model loaded) before an old one goes
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pwm
        app.kubernetes.io/component: api
    spec:
      # pwm refuses PWM_* variables that name no setting; service links would add PWM_<SERVICE>_* ones for every
      # Service of the namespace whose name starts with "pwm" (only the Service named exactly pwm is allowed).
      enableServiceLinks: false
      terminationGracePeriodSeconds: 40  # past api.sample_deadline_s (30 s): requests in flight finish
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: api
          image: pwm
          command: ["pwm", "serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: pwm-config
            - secretRef:
                name: pwm-secrets
          # Registering the shipped base models on an empty registry happens before the server listens: the
          # startup probe gives it 5 minutes before liveness counts.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 15
            timeoutSeconds: 3
            failureThreshold: 3
          # Ready once the database answers and a world model is loaded: a replica still loading a model gets no
          # traffic.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 6  # /readyz gives the database 5 s
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scratch
              mountPath: /var/lib/pwm
      volumes:
        # Scratch and caches only (the ONNX export of the served model, uploads while they stream): nothing
        # another pod needs, so nothing is lost with the pod.
        - name: scratch
          emptyDir:
            sizeLimit: 10Gi
---
apiVersion: v1
kind: Service
metadata:
  name: pwm
  labels:
    app.kubernetes.io/name: pwm
    app.kubernetes.io/component: api
spec:
  selector:
    app.kubernetes.io/name: pwm
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 8000
      targetPort: http
---
# Voluntary disruptions (a node drain) leave one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: pwm-api
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pwm
      app.kubernetes.io/component: api

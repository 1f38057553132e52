# The workers: each pod runs one simulation at a time on LEVEE_THREADS_PER_JOB cores. A pod
# that is stopped (scale-in, node drain) checkpoints its job within the grace period and the
# job resumes on another worker.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: levee-worker
  labels:
    app.kubernetes.io/name: levee
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: levee
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: levee
        app.kubernetes.io/component: worker
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: worker
          image: levee:latest
          args:
            - worker
            - --database
            - $(LEVEE_DATABASE_URL)
            - --data-dir
            - $(LEVEE_DATA_DIR)
            - --threads-per-job
            - $(LEVEE_THREADS_PER_JOB)
            - --lease-s
            - $(LEVEE_LEASE_S)
            - --max-jobs
            - "1"
          envFrom:
            - configMapRef:
                name: levee-config
          env:
            - name: LEVEE_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: levee-database
                  key: url
          resources:
            # one job of LEVEE_THREADS_PER_JOB threads; the el-shamy preset peaks near 70 MB
            requests:
              cpu: "4"
              memory: 512Mi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: jobs
              mountPath: /var/lib/levee
      volumes:
        - name: jobs
          persistentVolumeClaim:
            claimName: levee-jobs
---
# Scaling rule: simulations keep their cores busy, so CPU use tracks the work in hand. (With
# KEDA, scale on the queue instead: the Prometheus query levee_jobs{status="accepted"} from the
# API's /metrics.)
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: levee-worker
  labels:
    app.kubernetes.io/name: levee
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: levee-worker
  minReplicas: 1
  maxReplicas: 16
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 600

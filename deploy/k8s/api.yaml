# The API nodes: OGC API – Processes, live streams, dashboard. No simulations here.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: levee-api
  labels:
    app.kubernetes.io/name: levee
    app.kubernetes.io/component: api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: levee
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: levee
        app.kubernetes.io/component: api
    spec:
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: api
          image: levee:latest
          args:
            - serve
            - --bind
            - 0.0.0.0:8080
            - --workers
            - "0"
            - --data-dir
            - $(LEVEE_DATA_DIR)
            - --database
            - $(LEVEE_DATABASE_URL)
          envFrom:
            - configMapRef:
                name: levee-config
          env:
            - name: LEVEE_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: levee-database
                  key: url
          ports:
            - name: http
              containerPort: 8080
          livenessProbe:
            httpGet:
              path: /healthz
              port: 8080
            periodSeconds: 10
          readinessProbe:
            httpGet:
              path: /readyz
              port: 8080
            periodSeconds: 5
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: jobs
              mountPath: /var/lib/levee
      volumes:
        - name: jobs
          persistentVolumeClaim:
            claimName: levee-jobs
---
apiVersion: v1
kind: Service
metadata:
  name: levee-api
  labels:
    app.kubernetes.io/name: levee
spec:
  selector:
    app.kubernetes.io/name: levee
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 80
      targetPort: 8080

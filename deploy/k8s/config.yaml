# Settings shared by the API and the workers, and the database credentials.
apiVersion: v1
kind: ConfigMap
metadata:
  name: levee-config
  labels:
    app.kubernetes.io/name: levee
data:
  LEVEE_DATA_DIR: /var/lib/levee
  LEVEE_THREADS_PER_JOB: "4"
  LEVEE_LEASE_S: "30"
---
apiVersion: v1
kind: Secret
metadata:
  name: levee-database
  labels:
    app.kubernetes.io/name: levee
type: Opaque
stringData:
  # replace with your PostgreSQL (a managed service, or an operator such as CloudNativePG)
  url: postgres://levee:change-me@postgres.levee.svc:5432/levee
---
# Job folders (checkpoints, trajectories, probes) shared by every pod: ReadWriteMany
# (NFS, CephFS, EFS, Azure Files, Filestore).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: levee-jobs
  labels:
    app.kubernetes.io/name: levee
spec:
  accessModes:
    - ReadWriteMany
  resources:
    requests:
      storage: 200Gi

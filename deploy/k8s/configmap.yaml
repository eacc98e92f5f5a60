# The settings that are not secret (service/settings.py; every name must be a real setting, or pwm refuses to
# start). The pods share nothing but PostgreSQL and the bucket: PWM_DATA_DIR is each pod's own emptyDir.
apiVersion: v1
kind: ConfigMap
metadata:
  name: pwm-config
data:
  PWM_DATA_DIR: /var/lib/pwm
  PWM_LOG_LEVEL: INFO
  PWM_API__HOST: 0.0.0.0
  # Blobs, uploads, checkpoints and published models: `s3://bucket/prefix` on any S3-compatible store.
  PWM_STORAGE__URL: s3://pwm/data
  # Empty for AWS S3 itself; the store's URL for SeaweedFS, MinIO, Ceph and the like.
  PWM_STORAGE__ENDPOINT_URL: http://seaweedfs-s3.storage.svc:8333
  PWM_STORAGE__REGION: us-east-1

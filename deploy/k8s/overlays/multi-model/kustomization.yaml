# Several models in one pod: a model repository (docs/repository.md) on a volume, followed
# by polling, so a new version copied into the volume loads without a restart and a removed
# one unloads. Memory: each loaded version adds its own sessions (sea-tiny: ~15 MiB per
# instance); size the limit for every version the policies serve.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target:
      kind: ConfigMap
      name: sea-serve
    patch: |-
      - op: remove
        path: /data/SEA_MODEL
      - op: add
        path: /data/SEA_MODEL_REPOSITORY
        value: /models/repository
      - op: add
        path: /data/SEA_MODEL_CONTROL
        value: poll
      - op: add
        path: /data/SEA_REPOSITORY_POLL_SECS
        value: "30"
      - op: add
        path: /data/SEA_DEFAULT_MODEL
        value: sea-tiny
  - target:
      kind: Deployment
      name: sea-serve
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: "2", memory: 1Gi}
          limits: {cpu: "2", memory: 2Gi}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts
        value:
          - {name: models, mountPath: /models, readOnly: true}
      - op: add
        path: /spec/template/spec/volumes
        value:
          - name: models
            persistentVolumeClaim:
              claimName: sea-models

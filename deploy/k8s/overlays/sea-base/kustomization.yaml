# A larger bundle (sea-base: DINO ViT-S/16 + CLIP ViT-B/16, ~7 img/s and ~1.2 GB RSS per
# 2-vCPU replica in docs/benchmarks.md) mounted from a volume: more memory, a longer
# startup, the int8 vision file.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target:
      kind: ConfigMap
      name: sea-serve
    patch: |-
      - op: replace
        path: /data/SEA_MODEL
        value: /models/sea-base
      - op: add
        path: /data/SEA_VISION_FILE
        value: vision_int8
  - target:
      kind: Deployment
      name: sea-serve
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: "2", memory: 1536Mi}
          limits: {cpu: "2", memory: 2Gi}
      - op: replace
        path: /spec/template/spec/containers/0/startupProbe/failureThreshold
        value: 150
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

# One NVIDIA GPU per replica (docs/deploy.md, GPU): the image built with
# `--build-arg ORT=gpu --build-arg RUNTIME_IMAGE=<a CUDA 13 + cuDNN 9 runtime image>`,
# ONNX Runtime's CUDA provider (--device cuda: start-up fails rather than run on the CPU),
# the NVIDIA runtime class, a toleration for GPU-tainted nodes, sea-base from a volume.
# Not run on a GPU from this repository's CI (no GPU there).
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
        path: /data/SEA_DEVICE
        value: cuda
      - op: add
        path: /data/SEA_ORT_LIB
        value: /app/lib-gpu/libonnxruntime.so.1.31.1
      - op: add
        path: /data/SEA_MAX_BATCH_SIZE
        value: "16"
  - target:
      kind: Deployment
      name: sea-serve
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/image
        value: sea-serve:gpu
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests: {cpu: "4", memory: 4Gi, nvidia.com/gpu: 1}
          limits: {cpu: "4", memory: 6Gi, nvidia.com/gpu: 1}
      - op: replace
        path: /spec/template/spec/containers/0/startupProbe/failureThreshold
        value: 180
      - op: add
        path: /spec/template/spec/runtimeClassName
        value: nvidia
      - op: add
        path: /spec/template/spec/tolerations
        value:
          - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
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

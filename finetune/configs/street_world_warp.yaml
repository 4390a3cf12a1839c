# The example that runs from a fresh clone: the street world (patchwrap.evals.world) renders its own frames with
# metric depth, so no data set is needed. The street-world network (patchwrap.evals.reproduce:small_net, random
# init) is fine-tuned on warp patches of 8 training frames and validated on 2 frames it never trains on.
# Relative paths are relative to this file's folder: the frames are cached in <clone>/outputs/world/cache and the
# run is written to <clone>/outputs/finetune/street_world_warp, whatever the working directory.
#   .venv/bin/patchwrap finetune finetune/configs/street_world_warp.yaml            # a few minutes on 2 CPU cores
#   .venv/bin/patchwrap finetune finetune/configs/street_world_warp.yaml --resume   # continue after a kill
model:
  factory: patchwrap.evals.reproduce:small_net   # module:callable that builds the family's model
  adapter: baseline                              # a registered adapter (patchwrap adapters)
  # checkpoint: weights/start.safetensors        # a local file, loaded through the adapter
data:
  train: {kind: factory, factory: patchwrap.evals.reproduce:world_split,
          kwargs: {preset: kitti, split: train, count: 8, cache_dir: ../../outputs/world/cache}}
  val: {kind: factory, factory: patchwrap.evals.reproduce:world_split,
        kwargs: {preset: kitti, split: val, count: 2, cache_dir: ../../outputs/world/cache}}
patches:
  method: warp            # warp | crop | full
  size: [128, 192]        # h, w as the network sees them (no resize follows)
  patches_per_image: 2
  padding: 0.1            # the layout's margin: up to 10% of a patch may leave the image (invalid there)
  max_roll_deg: 5.0       # roll about the optical axis, composed into the patch rotation
loss: {name: silog}       # alpha 10, lambda 0.85 (auto: the family's own loss)
optimizer: {name: adam, lr_encoder: 1.0e-3, lr_decoder: 1.0e-3}
schedule: {name: poly, power: 0.9}
epochs: 4                 # 8 frames x 2 patches / batch 2 = 8 steps an epoch: 32 steps
batch_size: 2
precision: fp32           # bf16 on CPU or GPU, fp16 (loss scaling) on GPU
validation: {metric: abs_rel, max_images: 2, every_epochs: 2}
out_dir: ../../outputs/finetune/street_world_warp

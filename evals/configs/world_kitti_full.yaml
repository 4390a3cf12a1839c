# Street-world reproduction of the seed paper's table 1: the full model on the kitti preset.
# Same network, data, optimiser and budget for full, crop and warp; only the patch extraction differs.
#   .venv/bin/patchwrap finetune evals/configs/world_kitti_full.yaml
model: {factory: patchwrap.evals.reproduce:small_net, adapter: baseline}
data:
  train: {kind: factory, factory: patchwrap.evals.reproduce:world_split,
          kwargs: {preset: kitti, split: train, count: 100, cache_dir: ../../outputs/world/cache}}
  val: {kind: factory, factory: patchwrap.evals.reproduce:world_split,
        kwargs: {preset: kitti, split: val, count: 4, cache_dir: ../../outputs/world/cache}}
patches: {method: full, patches_per_image: 4}
loss: {name: silog}
optimizer: {name: adam, lr_encoder: 1.0e-3, lr_decoder: 1.0e-3}
schedule: {name: poly, power: 0.9}
steps: 200
batch_size: 2
seed: 0
validation: {max_images: 4}
out_dir: ../../outputs/repro/world_kitti_full

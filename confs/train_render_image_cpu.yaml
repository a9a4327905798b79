# RenderImageNet (the paper's ablation baseline: RenderNet's input -> a synthesised image, on which XFeat then
# runs), trained by the same script as RenderNet, CPU-sized, over hloc_rendernet.train.default_conf (this file sets
# only what differs from it):
#   python -m hloc_rendernet.train --conf confs/train_render_image_cpu.yaml --output outputs/train_render_image
# Same data, pairs, stages and checkpoints as confs/train_cpu.yaml (pretraining on the `demo` preset's generated
# ScanNet-layout sequences, scene0001_00 held out for the validation loss; add `--finetune datasets/demo` to
# fine-tune on the demo database's cutouts). The checkpoints are for build_virtual_db --mode render_image.
# Loss (the default image_weight 1, feature_weight 0.1): L1 between the synthesised and the real target image over
# all pixels + feature_weight x the masked L2 between XFeat's dense maps of the synthesised and of the real image
# (see hloc_rendernet/train_losses.py). The global teacher is named in the checkpoints, as for RenderNet; with
# fine-tuning, finetune.global_model_path (the database's gem .npz) is only named there too.
# 2 epochs x 100 steps of batch 2 at 320 x 240 (network size 320 x 224): 1.5 - 4 s a step on one (shared) core.
data:
  scannet_dir: datasets/demo/scannet
  synthetic: {preset: demo, seed: 0}
  frame_window: 6          # frames are ~0.3 m apart
model:
  architecture: render_image
  channels: 32             # at full resolution; min(32 * 2^l, max_channels) at level l
  levels: 3                # U-Net down to 1/8, where F_p enters (0: the plain 3-conv network)
  max_channels: 128
train:
  pairs_per_epoch: 200
  batch_size: 2
  lr: 1.0e-3
cache: {max_frames: 128}
finetune:
  pairs_per_epoch: 200

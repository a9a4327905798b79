# RenderNet distillation, CPU-sized (python -m hloc_rendernet.train --conf confs/train_cpu.yaml --output outputs/train).
# Pretraining on the `demo` preset's generated ScanNet-layout sequences (2 scenes x 30 frames; generated into
# datasets/demo if missing), scene0001_00 held out for the validation loss. 2 epochs x 100 steps of batch 2
# at 320 x 240: a few seconds a step on a 2-core CPU (about 10 minutes; more on a loaded machine).
# Add `--finetune datasets/demo` to fine-tune on the demo database's cutouts; set finetune.global_model_path
# to the database's gem .npz (written by extract_global) so that RenderNet_G outputs the database's space.
seed: 0
data:
  scannet_dir: datasets/demo/scannet
  synthetic: {preset: demo, seed: 0}
  image_size: [320, 240]
  num_sources: 4
  frame_window: 6          # frames are ~0.3 m apart
  max_distance: 1.5
  min_cos: 0.5
  neighbour_pool: 8
  val_split: scenes
  val_num_scenes: 1
teachers:
  local: {name: xfeat, max_keypoints: 1024, detection_threshold: 0.05}
  global: {name: gem, model_path: null, fit_max_frames: 2000}
# Local loss at the projected keypoints, in build_virtual_db's keypoint_correction form, contrastive (InfoNCE over
# the target's keypoints). Against the paper's cell loss (local_at: cells, as in train_paper.yaml) it is level in
# correct matches (fine-tuning costs both 6-7% of the projected descriptors') with a higher precision, and level in
# localization: the numbers do not settle the choice (README, "Does the revision help?").
loss: {global_weight: 1.0, local_weight: 1.0, mask_dilation: 1, normalize_local: true,
       local_at: keypoints, keypoint_form: keypoint_correction, keypoint_loss: contrastive, temperature: 0.05}
train:
  epochs: 2
  pairs_per_epoch: 200
  batch_size: 2
  lr: 1.0e-4
  val_pairs: 16
  checkpoint_every: 50
  device: auto
  amp: true
cache: {max_frames: 320}  # the demo database's 288 cutouts all stay cached in fine-tuning (resume-free: same steps)
finetune:
  dataset_dir: null
  global_model_path: null
  max_distance: 3.0
  min_cos: 0.5
  val_frame_every: 10
  epochs: 1
  pairs_per_epoch: 200

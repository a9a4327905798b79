# RenderNet distillation, CPU-sized (python -m hloc_rendernet.train --conf confs/train_cpu.yaml --output outputs/train),
# over hloc_rendernet.train.default_conf, which holds every key and its default (this file sets only what differs).
# Pretraining on the `demo` preset's generated ScanNet-layout sequences (2 scenes x 30 frames; generated into
# datasets/demo if missing), scene0001_00 held out for the validation loss. 2 epochs x 100 steps of batch 2
# at 320 x 240: a few seconds a step on a 2-core CPU (about 10 minutes; more on a loaded machine).
# Add `--finetune datasets/demo` to fine-tune on the demo database's cutouts; set finetune.global_model_path
# to the database's gem .npz (written by extract_global) so that RenderNet_G outputs the database's space.
data:
  scannet_dir: datasets/demo/scannet
  synthetic: {preset: demo, seed: 0}
  frame_window: 6          # frames are ~0.3 m apart
# Local loss at the projected keypoints, in build_virtual_db's keypoint_correction form, contrastive (InfoNCE over
# the target's keypoints). Against the paper's cell loss (local_at: cells, as in train_paper.yaml) it is level in
# correct matches (fine-tuning costs both 6-7% of the projected descriptors') with a higher precision, and level in
# localization: the numbers do not settle the choice (docs/results.md, "Does the revision help?").
loss: {local_at: keypoints, keypoint_loss: contrastive}
train:
  pairs_per_epoch: 200
  batch_size: 2
cache: {max_frames: 320}  # the demo database's 288 cutouts all stay cached in fine-tuning (resume-free: same steps)
finetune:
  pairs_per_epoch: 200

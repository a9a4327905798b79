# RenderNet distillation, the long CPU schedule, over hloc_rendernet.train.default_conf (this file sets only what
# differs from it):
#   python -m hloc_rendernet.train --conf confs/train_long_cpu.yaml --output outputs/train_long --finetune DATASET_DIR --resume
# Pretraining: 20 epochs x 500 steps of batch 2 at 320 x 240 (10,000 steps, 20,000 pairs) on the `sequences`
# preset's 40 generated ScanNet-layout sequences of 100 frames (buildings of their own: storey heights and the
# other ranges of that preset, no InLoc-layout preset's), the last 4 scenes held out for the validation loss;
# generated into datasets/sequences if missing (about 23 minutes on 2 idle cores; resumed if interrupted).
# Then fine-tuning on DATASET_DIR's cutouts: 2 epochs x 500 steps. The cost on one core is about 1.5 s a step
# (docs/results.md, "The long CPU schedule"): about 4.2 hours of pretraining, 23 minutes of fine-tuning; rerun the
# same command (--resume) to continue an interrupted run: resume is bit-identical on the CPU, and the teacher cache
# (cache.teacher) keeps the 4,000 frames' teacher outputs on disk (about 6.8 GB) so that a resumed run does not
# compute them again.
# The loss is train_cpu.yaml's (contrastive, at the projected keypoints), so that the two schedules differ in the
# data and the number of steps only. The global teacher (gem) is fitted on 2,000 of the sequences' training
# frames and kept for fine-tuning (finetune.global_model_path: pretrain): a generic teacher, not fitted on the
# database; describe the database with it (extract_global --fixed_model OUTPUT/pretrain/global-teacher.npz) so
# that the real and the virtual views' global descriptors share it.
data:
  scannet_dir: datasets/sequences/scannet
  synthetic: {preset: sequences, seed: 0}
  frame_window: 6          # frames are ~0.3 m apart
  val_num_scenes: 4
loss: {local_at: keypoints, keypoint_loss: contrastive}
train:
  epochs: 20
  pairs_per_epoch: 1000
  batch_size: 2
  val_pairs: 64
  checkpoint_every: 100
cache: {max_frames: 1024, teacher: true}  # about 5.4 MB a frame in memory (11 GB held 2,048); an evicted frame
                                          # is loaded from the teacher cache (a few ms), not computed again
finetune:
  global_model_path: pretrain
  epochs: 2
  pairs_per_epoch: 1000

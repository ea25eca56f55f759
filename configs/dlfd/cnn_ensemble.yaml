# Bagged copies of the recommended real-data model (configs/dlfd/best.yaml): the paper's CNN ensemble, 5 members.
#
# Each member is best.yaml's F-CNN correcting the last-command baseline over the next 25 commands, at most 8
# epochs with early stopping (best.yaml's best epoch was 7); member k trains on a bootstrap resample of trials
# 1-40 (drawn with replacement, seed k), one member after another. The prediction is the members' mean and
# their spread the confidence band, calibrated on the validation trials 41-45 (split conformal, one factor per
# horizon step and pose element; ensemble/ensemble-calibrated.ckpt); test trials 46-50. A killed run resumes
# with the same command (finished members load, the member it was on resumes from its last.ckpt).
# Measured (2 CPU cores, frame cache built, dlfd_lightning 0.4.0, niced beside other jobs): 53 min 35 s. Mean
# position error at steps 1 / 10 / 25, validation: 0.01159 / 0.2547 / 0.8175 mm vs last_command 0.01184 /
# 0.2700 / 0.9037 (2-10% lower); test: 0.01196 / 0.2237 / 0.8281 vs 0.01240 / 0.2373 / 0.9331 (4-11% lower), as
# accurate as one best.yaml model. Calibrated band: 94.7-97.5% of the test positions inside at every step.
#
#   python -m dlfd_lightning fit --config configs/dlfd/cnn_ensemble.yaml --data.source.root ../shared/d-lfd
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 8
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/cnn_ensemble
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best  # the best validation epoch's weights, under one name
        monitor: val/loss
        mode: min
    # the newest weights, rewritten at every epoch's end: what a killed run resumes from (since Lightning
    # 2.6, save_last copies the best checkpoint, not the newest)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
    - class_path: lightning.pytorch.callbacks.EarlyStopping
      init_args:
        monitor: val/loss
        mode: min
        patience: 3
model:
  class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
  init_args:
    members: 5
    bootstrap: trial
    member:
      class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
      init_args:
        encoder:
          backbone: fcnn
          kwargs:
            widths: [16, 32, 64]
            spatial_softmax: true
        cross_weight: 10.0
        fusion:
          image_features: 30
          state_features: 25
          calibration_features: 25
        head_hidden: [64]
        residual_to: last_command
        loss: l1
        augment:
          shift: 2
          jitter: 0.2
        optimizer:
          class_path: torch.optim.AdamW
          init_args:
            lr: 0.0001
            weight_decay: 0.01
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left, p2_left]
    sync: auto
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    image_size: [61, 78]
  windows:
    window: 2
    sample_stride: 3
    horizon: 25
  state:
    command_history: 3
    include_velocity: true
    include_progress: true
    include_pose: false
  loader:
    batch_size: 32
    num_workers: 1

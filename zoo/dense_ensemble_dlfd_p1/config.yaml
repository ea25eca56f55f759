# The zoo entry dense_ensemble_dlfd_p1: configs/dlfd/best_history_ensemble.yaml's recipe (its online rule
# adapt_offset_gate included) trained to deploy, on every trial of the public release: 1-45 train (resampled
# per member), the newest 46-50 validate (early stopping, the band, the online rule), no test split (its
# out-of-fold figures come from cv --scheme forward: docs/cv/best_history_ensemble-forward.md).
#
#   python -m dlfd_lightning fit --config zoo/dense_ensemble_dlfd_p1/config.yaml
#   python -m dlfd_lightning zoo export outputs/zoo/dense_ensemble_dlfd_p1/ensemble/ensemble-calibrated.ckpt zoo/dense_ensemble_dlfd_p1
seed_everything: 0
test_after_fit: true
# the online rule shipped with the model, chosen on the validation trials after fit and kept in the calibrated
# checkpoint: the correction re-weighted and shifted on each trial's own record, then gated toward
# last_command, the band re-scaled by its own misses (dlfd_lightning.evaluation.online; chosen on the forward
# folds: docs/cv/best_history_ensemble-forward.md)
online: adapt_offset_gate
trainer:
  max_epochs: 60
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/zoo/dense_ensemble_dlfd_p1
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
        patience: 8
model:
  class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
  init_args:
    members: 5
    bootstrap: trial
    member:
      class_path: dlfd_lightning.tasks.sequence.RecurrentTask
      init_args:
        head: dense
        dense: [256, 128]
        fusion:
          image_features: 30
          state_features: 32
          calibration_features: 0
        residual_to: last_command
        loss: l1
        augment:
          command_offset: 0.05  # a steady servo error per window (best_history.yaml)
        optimizer:
          class_path: torch.optim.AdamW
          init_args:
            lr: 0.0003
            weight_decay: 0.01
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left]
    sync: auto
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45]
    val_trials: [46, 47, 48, 49, 50]
    test_trials: []
  frames:
    encoder_ckpt: zoo:fcnn_dlfd_p1
    image_size: [61, 78]
  windows:
    window: 25
    sample_stride: 1
    horizon: 25
  state:
    command_history: 3
    include_velocity: true
    include_progress: false
    include_pose: false
  loader:
    batch_size: 128
    num_workers: 1

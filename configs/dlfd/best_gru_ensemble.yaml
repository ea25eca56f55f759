# Bagged GRU heads on the frozen features of the recommended model's encoder (the zoo entry fcnn_dlfd_p1),
# trained on trials 1-40: five members of configs/dlfd/best_gru.yaml, each on a bootstrap resample of the
# training trials (drawn with replacement, seed k), one after another; the prediction is their mean, their
# spread the confidence band, calibrated on the validation trials (ensemble/ensemble-calibrated.ckpt, the zoo
# entry gru_ensemble_dlfd_p1). A killed run resumes with the same command.
# Split: train 1-40, validation 41-45, test 46-50: the encoder's own.
#
#   python -m dlfd_lightning fit --config configs/dlfd/best_gru_ensemble.yaml --data.source.root ../shared/d-lfd
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 12
  accelerator: auto
  devices: 1
  log_every_n_steps: 20
  default_root_dir: outputs/dlfd/best_gru_ensemble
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
      class_path: dlfd_lightning.tasks.sequence.RecurrentTask
      init_args:
        head: gru
        hidden: [150, 100]
        dense: [50, 40]
        fusion:
          image_features: 30
          state_features: 25
          calibration_features: 25
        residual_to: last_command
        loss: l1
        optimizer:
          class_path: torch.optim.AdamW
          init_args:
            lr: 0.0001
            weight_decay: 0.01
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left]
    sync: auto
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    encoder_ckpt: zoo:fcnn_dlfd_p1
    image_size: [61, 78]
  windows:
    window: 10
    sample_stride: 2
    horizon: 25
  state:
    command_history: 3
    include_velocity: true
    include_progress: true
    include_pose: false
  loader:
    batch_size: 32
    num_workers: 1

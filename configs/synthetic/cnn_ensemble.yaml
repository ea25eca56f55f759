# Bagged quickstart F-CNNs on the quickstart's synthetic data: the paper's CNN ensemble, 5 members.
#
# Each member is the quickstart model (configs/quickstart.yaml: F-CNN 16-32-64 with a spatial softmax,
# correcting the last-command baseline), 10 epochs; member k trains on a bootstrap resample of the 45
# training trials (drawn with replacement, seed k), one member after another. The prediction is the
# members' mean, their spread the confidence band, calibrated on the validation trials
# (ensemble/ensemble-calibrated.ckpt). The test adds the band raw and calibrated (cover95, width_mm, nll) and
# the error of the ensembles of the first 1..5 members. A killed run resumes with the same command.
# Budget (2 CPU cores): not yet measured as a whole; each member is 10 epochs of the quickstart's F-CNN (0.8's
# quickstart, 15 epochs every 2nd sample, measured 4 min 39 s to 7 min 24 s), so expect 20-30 minutes for the five.
#
#   python -m dlfd_lightning fit --config configs/synthetic/cnn_ensemble.yaml
#   python -m dlfd_lightning predict --config configs/synthetic/cnn_ensemble.yaml \
#       --ckpt_path outputs/synthetic/cnn_ensemble/ensemble/ensemble-calibrated.ckpt
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/synthetic/cnn_ensemble
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best  # the best validation epoch's weights, under one name
        monitor: val/model/AE
        mode: min
    # the newest weights, rewritten at every epoch's end: what a killed run resumes from (since Lightning
    # 2.6, save_last copies the best checkpoint, not the newest)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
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
        cross_weight: 100.0
        fusion:
          image_features: 30
          state_features: 25
          calibration_features: 25
        head_hidden: [20]
        residual_to: last_command
        loss: l1
        optimizer:
          class_path: torch.optim.Adam
          init_args:
            lr: 0.001
data:
  source:
    root: data/synthetic
    views: [p1_left, p2_left]
  synthetic:
    trials: 80
    samples: [60, 90]
  frames:
    image_size: [61, 78]
  windows:
    window: 1
    sample_stride: 2
  loader:
    batch_size: 32

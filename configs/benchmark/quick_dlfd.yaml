# The paper's two tables on the real d-lfd data, quick budget (2 CPU cores, within 60 minutes once the frame
# cache exists), under one protocol: every row trained and tested with seeds 0, 1, 2 on trials 1-40 (train),
# 41-45 (validation), 46-50 (test), 61 x 78 frames of p1_left, every 6th sample a training item, the next 25
# commands of Arm 2 (1 s) as the target, the state of configs/dlfd/best.yaml (relative to the trial: the last
# step, the last 3 commands, both arms' progress); every model corrects last_command. The feed-forward rows
# read 2 steps; the recurrent rows read 5 steps of the F-CNN row's frozen features (the same seed's best
# checkpoint); KF-RMLP predicts the next command only (horizon 1). Trials 51-60 are not used.
#
#   python -m dlfd_lightning benchmark --config configs/benchmark/quick_dlfd.yaml --data.source.root ../shared/d-lfd
out: outputs/benchmark/quick_dlfd
seeds: [0, 1, 2]
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left]
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    image_size: [61, 78]
  windows:
    window: 2
    sample_stride: 6
    horizon: 25
  state:
    command_history: 3
    include_velocity: true
    include_progress: true
    include_pose: false
  loader:
    batch_size: 32
    num_workers: 1
trainer:
  max_epochs: 3
  accelerator: auto
  devices: 1
  log_every_n_steps: 10
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best
        monitor: val/loss
        mode: min
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
definitions:  # shared settings the rows refer to (YAML anchors); not read otherwise
  cnn: &cnn
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    head_hidden: [20]
    residual_to: last_command
    loss: l1
    optimizer: &adam
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
  recurrent: &recurrent
    hidden: [64]
    dense: [32]
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    residual_to: last_command
    loss: l1
    optimizer: *adam
rows:
  - name: LeNet
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: lenet}}}
  - name: AlexNet
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: alexnet}}}
  - name: VGG19
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: vgg19}}}
    trainer: {limit_train_batches: 8}  # by far the slowest backbone: 8 batches an epoch fit the budget
  - name: ResNet18
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: resnet18}}}
  - name: GoogLeNet
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: googlenet}}}
  - name: F-CNN
    model:
      class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
      init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 10.0}
  - name: F-CNN, blanked images
    blank_images: true
    model:
      class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
      init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 10.0}
  - name: LSTM
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: lstm}}
  - name: GRU
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: gru}}
  - name: RNN
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: rnn}}
  - name: CNN-Ensemble
    table: recurrent
    model:
      class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
      init_args:
        members: 3
        bootstrap: trial
        member:
          class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
          init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 10.0}
  - name: GRU-Ensemble
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model:
      class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
      init_args:
        members: 3
        bootstrap: trial
        member: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: gru}}
  - name: KF-RMLP
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5, horizon: 1}}
    model:
      class_path: dlfd_lightning.tasks.kf_rmlp.KFRMLPTask
      init_args: {hidden_sizes: [20], fusion: {image_features: 30, state_features: 25, calibration_features: 25}, filter: {anneal_steps: 300}, residual_to: last_command}

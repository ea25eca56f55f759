# The paper's two tables on the real d-lfd data, full budget (a GPU), under the quick config's protocol at the
# paper's sizes: 122 x 155 frames of p1_left and p2_left, every sample a training item, 20 epochs with early
# stopping, windows of 10 steps for the recurrent rows, 5 members per ensemble, seeds 0, 1, 2. Not measured on
# the CPU machine this package is developed on.
#
#   python -m dlfd_lightning benchmark --config configs/benchmark/full_dlfd.yaml --data.source.root ../shared/d-lfd
out: outputs/benchmark/full_dlfd
seeds: [0, 1, 2]
data:
  source:
    root: ../shared/d-lfd
    views: [p1_left, p2_left]
  split:
    train_trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40]
    val_trials: [41, 42, 43, 44, 45]
    test_trials: [46, 47, 48, 49, 50]
  frames:
    image_size: [122, 155]
  windows:
    window: 2
    sample_stride: 1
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
  max_epochs: 20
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
    - class_path: lightning.pytorch.callbacks.EarlyStopping
      init_args:
        monitor: val/loss
        mode: min
        patience: 3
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
    data: {windows: {window: 10}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: lstm}}
  - name: GRU
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 10}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: gru}}
  - name: RNN
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 10}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: rnn}}
  - name: CNN-Ensemble
    table: recurrent
    model:
      class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
      init_args:
        members: 5
        bootstrap: trial
        member:
          class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
          init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 10.0}
  - name: GRU-Ensemble
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 10}}
    model:
      class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
      init_args:
        members: 5
        bootstrap: trial
        member: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: gru}}
  - name: KF-RMLP
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 10, horizon: 1}}
    model:
      class_path: dlfd_lightning.tasks.kf_rmlp.KFRMLPTask
      init_args: {hidden_sizes: [20], fusion: {image_features: 30, state_features: 25, calibration_features: 25}, filter: {anneal_steps: 3000}, residual_to: last_command}

# The default callbacks plus BEV pictures for the loggers (inmp.lit.media.BevMediaCallback):
# every `every_n_val_steps`-th validation batch (rank 0) -> wandb image `val/bev`, and a PNG
# under <output_dir>/media/ when a logger cannot take images (CSV).
#   python -m inmp.train callbacks=media
#   python -m inmp.train callbacks=media callbacks.media.every_n_val_steps=10
# (callbacks=default already has it every 50 validation batches; this file tunes it.)
defaults:
  - default
  - _self_

media:
  _target_: inmp.lit.media.BevMediaCallback
  every_n_val_steps: 50      # validation batches between two pictures
  sample_index: 0            # which sample of the batch
  key: val/bev

"""A small segmentation network trained on exported HDF5 shards, and prediction with it.

    config.py     TrainConfig: inputs, classes, size, epochs, optimiser, augmentation
    shards.py     HDF5 exports -> class list, index sha256s, frames at the network's size
    net.py        the U-Net-style encoder-decoder (PyTorch)
    augment.py    flips, colour jitter and small crops on a batch, from a seeded generator
    model_dir.py  MODEL_DIR: model.json, model.pt (weights), checkpoint.pt (for --resume)
    train.py      the training loop: weighted loss, checkpoint every epoch, resume
    predict.py    masks, per-class probabilities and overlay sheets for sessions or images
    progress.py   Rich progress (loss, frames/s) or none
    cli.py        `robolabel train`, `robolabel predict`

torch is imported only by net.py, augment.py, train.py and predict.py, and they are imported
only when a command runs, so the rest of robolabel works without it.
"""

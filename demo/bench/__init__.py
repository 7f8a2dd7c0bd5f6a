"""The demo benchmark: demo-corpus mosaics and pictures with gold answers (`build`)."""

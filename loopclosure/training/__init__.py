"""Training of the PSE-Match network: place sets, the divergence loss and the training loop."""

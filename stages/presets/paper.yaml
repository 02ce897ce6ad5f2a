# The paper's settings (Chen et al. 2023) are the Params defaults; this preset names them
# explicitly only where a GPU run differs from a default.
run:
  seed: 0
  device: auto

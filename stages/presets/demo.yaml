# The demo: synthetic videos, small models, CPU, minutes. Every section overrides only what
# differs from the paper's settings (the Params defaults).
run:
  seed: 0
  device: auto

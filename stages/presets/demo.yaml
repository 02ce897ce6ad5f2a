# The demo: synthetic videos, small models, CPU, minutes. Each section overrides only what
# differs from the paper's settings (the Params defaults).
run:
  seed: 0
  device: auto

simulate:
  larvae: 4          # one video per larva; one of them becomes the test split
  seconds: 150       # 450 frames at 3 FPS per larva, before still periods are cut
  size: [384, 384]   # 96 px/mm: the larva is about 96 px long (the paper: 2000 px, 500 px/mm)

windows:
  step: 5            # twice the paper's overlap: more windows from the demo's 10 minutes of video

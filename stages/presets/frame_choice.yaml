# Issue 32: which frames a round should annotate, measured. Layered over the demo preset on a
# finished demo's folders (`make frame-choice`: its labels, round 0's keypoint model, frames,
# clips, crops and truth are read, not changed), in work/frame-choice: round 1 trained again from
# round 0's model with the frames the queue chose, and with as many chosen at random, evenly in
# time and by DeepLabCut's k-means, over 5 seeds (stages/scoring/refine_baseline.py). 20
# trainings of round 1's 200 steps: 35-45 minutes on the project's 2-core CPU (44.5 with other
# work beside it) when the demo trained on batches of 32; its batches of 16 halve every step
# (the whole not timed since).
refine-baseline:
  strategies: [queue, random, uniform, kmeans]
  seeds: 5

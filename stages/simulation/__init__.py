"""The demo's world: synthetic GCaMP larva videos with exact ground truth (simulate) and its
parts: body model, drives, renderer, nuisances, the simulated annotator, pretraining renders."""

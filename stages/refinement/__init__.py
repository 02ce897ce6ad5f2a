"""Step 4: the frames the models likely got wrong (outliers), the refinement rounds' driver and
ledger (refine), pretraining on simulated larvae (pretrain, target_look)."""

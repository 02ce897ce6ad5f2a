"""Helpers of the `simulate` stage: body model, drives, renderer, annotator, report."""

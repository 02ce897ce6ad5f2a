"""Step 1: videos in (ingest), 100 FPS to 3 FPS (downsample), still periods cut into clips
(clips)."""

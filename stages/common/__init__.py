"""What every step uses and no stage owns: the larva skeleton and its geometry, video reading,
drawing, the larvaworld tracks, the vision trainers' shared machinery."""

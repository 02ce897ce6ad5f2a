"""Step 2: the frames people annotate in labelme (sample), the rounds' export (export) and
import (import_annotations), `dlpose annotate` and `dlpose clean` (commands), and the keypoint
picture of the annotation guide (picture)."""

"""The `queue` artifact: queue.csv, the frames the outlier detector queued for the next round."""

from __future__ import annotations

QUEUE_FILE = "queue.csv"

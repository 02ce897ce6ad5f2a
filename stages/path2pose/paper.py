"""The paper's published figures (Tables 1-2, the long sequences' ANOVA) and their labels, which
the evaluation and the report print beside ours."""

from __future__ import annotations

#: The paper's Tables 1 and 2: classification accuracy (%), FP rate (%), FDD.
PAPER = {
    "cnn": (90.82, 2.45, 22.45),
    "rnn": (90.32, 2.32, 21.88),
    "mann": (78.65, 5.33, 15.45),
    "path2pose": (74.81, 5.97, 11.66),
    "variant_lstm": (88.42, 3.21, 19.86),
    "variant_gcn": (77.74, 5.03, 16.58),
}


TABLE1 = ("cnn", "rnn", "mann", "path2pose")


TABLE2 = ("variant_lstm", "variant_gcn", "path2pose")


LABELS = {
    "cnn": "CNN (Liu XL et al., 2021)",
    "rnn": "RNN (Fragkiadaki et al., 2015)",
    "mann": "MANN (Zhang H et al., 2018)",
    "path2pose": "Path2Pose",
    "variant_lstm": "Variant LSTM",
    "variant_gcn": "Variant GCN",
}


#: The paper's long-sequence ANOVA p-values across 4 pieces (Fig. 7).
PAPER_LONG_P = {"path_nmpjpe": 0.9311, "accuracy": 0.2028, "fp_rate": 0.5143}

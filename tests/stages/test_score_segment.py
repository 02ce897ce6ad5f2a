"""stages/scoring/score_segment.py: the rounds' segmentation figures, kept while their segmenter
is still the chain's."""

from stages.scoring.score_segment import round_history


def figures(model: str, iou: float) -> dict:
    return {"model": model, "mask_iou": iou}


def test_earlier_rounds_are_kept_while_the_chain_names_their_segmenter():
    # rounds 0 and 1 used round 0's segmenter; round 2's corrections retrained it
    segmenter = {"model": "b", "chain": [[0, "a"], [2, "b"]]}
    previous = {"0": figures("a", 0.70), "1": figures("a", 0.70)}
    history = round_history(previous, segmenter, 2, figures("b", 0.90))
    assert history == {"0": figures("a", 0.70), "1": figures("a", 0.70), "2": figures("b", 0.90)}


def test_a_retrained_earlier_round_or_a_removed_later_one_drops_its_figures():
    # round 0's annotations changed: its segmenter is another, so its old figures are stale
    segmenter = {"model": "a2", "chain": [[0, "a2"]]}
    previous = {"0": figures("a", 0.70), "1": figures("a", 0.72), "2": figures("b", 0.90)}
    assert round_history(previous, segmenter, 1, figures("a2", 0.8)) == {"1": figures("a2", 0.8)}
    # the same segmenter, but round 2 taken away: rounds past the current one are dropped
    segmenter = {"model": "a", "chain": [[0, "a"]]}
    history = round_history(previous, segmenter, 1, figures("a", 0.72))
    assert history == {"0": figures("a", 0.70), "1": figures("a", 0.72)}

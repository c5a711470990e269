"""The numbers the paper reports, transcribed from `paper/lfm3d-paper.tex` (tests/test_paper.py
reads them back from the LaTeX), so RESULTS.md can print ours beside them. Accuracies are
percentages; splits are the paper's column groups.

The paper evaluates on Objectron; here the same rows run on held-out renders and the
temple photographs (see RESULTS.md for which stand-in each row uses).
"""
from __future__ import annotations

ACC = ("acc@5", "acc@10", "acc@15")


def _rows(text: str, splits: tuple[str, ...]) -> dict[str, dict[str, dict[str, float | None]]]:
    """Parse 'name | a b c | a b c ...' lines ('-' = not reported) into row -> split -> metric."""
    table = {}
    for line in text.strip().splitlines():
        name, *groups = [part.strip() for part in line.split("|")]
        if len(groups) != len(splits):
            raise ValueError(f"expected {len(splits)} groups: {line}")
        table[name] = {
            split: {m: (None if v == "-" else float(v)) for m, v in zip(ACC, group.split())}
            for split, group in zip(splits, groups)
        }
    return table


# Table 1: relative pose on Objectron 90-120 deg pairs.
TABLE1 = _rows("""
SIFT + MNN | 4.0 7.8 11.8 | 4.6 9.0 13.2 | 4.8 9.2 12.9
SIFT + NN/Ratio | 4.4 8.7 13.2 | 4.3 9.0 13.0 | 4.4 8.5 12.5
NOCS + Sparse-PnP | 4.8 18.4 33.4 | - - - | - - -
NOCS + Dense-PnP | 4.2 18.9 34.9 | - - - | - - -
LoFTR | 1.9 4.0 5.7 | 4.9 8.4 10.4 | 4.4 6.3 7.7
SuperPoint + MNN | 3.4 7.1 11.1 | 2.7 5.9 8.8 | 5.9 10.7 14.8
SuperPoint + NN/Ratio | 4.0 7.8 11.9 | 3.0 6.6 10.2 | 4.9 9.5 13.9
SuperPoint + SG-MegaDepth | 2.6 5.6 8.6 | 2.7 5.5 8.6 | 6.4 9.8 12.5
SuperPoint + SG-Finetuned (class specific) | 11.0 22.2 31.6 | 10.6 21.4 29.2 | - - -
SuperPoint + SG-Finetuned (generic) | 5.5 12.7 19.2 | 10.4 19.9 27.3 | 17.7 26.9 32.4
SuperPoint + LFM-3D (class specific, NOCS) | 14.3 29.3 40.2 | - - - | - - -
SuperPoint + LFM-3D (class specific, MDE) | 7.4 16.3 24.2 | 11.8 22.4 30.7 | - - -
SuperPoint + LFM-3D (generic, MDE) | 6.3 15.1 22.8 | 13.0 25.7 34.3 | 19.1 28.9 34.5
""", ("shoe", "camera", "unseen"))

# Table 2 (appendix), shoe. The first two rows are MegaDepth SP+SG models without finetuning:
# the official release and the paper's own (its appendix: "roughly equivalent"; Table 1's
# SG-MegaDepth); the filtering rows keep the finetuned SP+SG's candidates whose NOCS lie within
# d; the last row is Table 1's LFM-3D (NOCS). rows.TABLE2_PAPER_ROWS places ours beside them.
TABLE2 = _rows("""
Official SP+SG release | 2.3 4.8 7.2
SuperPoint + SuperGlue (ours) | 2.6 5.6 8.6
SP+SG w/ NOCS filtering (d = 0.03) | 8.4 18.5 25.3
SP+SG w/ NOCS filtering (d = 0.05) | 9.6 19.7 27.6
SP+SG w/ NOCS filtering (d = 0.1) | 10.5 21.5 29.7
SP+SG w/ NOCS filtering (d = 0.2) | 10.8 22.1 30.6
SP+SG w/ NOCS filtering (d = 0.5) | 10.8 22.2 30.6
SP + LFM-3D | 14.3 29.3 40.2
""", ("shoe",))

# Table 3 (appendix): per unseen class.
TABLE3 = _rows("""
SIFT + MNN | 3.7 7.6 11.1 | 8.8 15.1 19.6 | 4.2 7.9 11.0 | 2.7 5.5 8.1 | 4.6 9.7 14.7
SIFT + NN/Ratio | 4.1 7.9 11.8 | 6.0 11.2 15.6 | 3.9 7.4 10.8 | 3.2 6.4 9.5 | 4.7 9.7 14.6
LoFTR | 0.6 1.4 2.1 | 6.3 7.9 9.3 | 10.7 14.1 16.1 | 2.8 4.8 6.2 | 1.7 3.4 4.7
SuperPoint + MNN | 4.4 8.6 13.0 | 10.5 17.1 21.9 | 7.7 13.1 17.1 | 3.1 6.3 9.3 | 3.6 8.3 12.9
SuperPoint + NN/Ratio | 4.7 9.3 13.8 | 8.1 14.3 19.2 | 5.0 9.6 13.7 | 3.3 6.7 10.2 | 3.5 7.8 12.4
SuperPoint + SG-MegaDepth | 2.1 4.4 6.6 | 10.9 14.6 17.2 | 13.0 17.8 20.6 | 2.5 5.2 7.6 | 3.4 7.0 10.5
SuperPoint + SG-Finetuned (generic) | 3.8 7.7 11.6 | 33.4 48.2 53.8 | 35.5 46.5 51.6 | 5.0 9.6 13.7 | 10.6 22.6 30.9
SuperPoint + LFM-3D (generic, MDE) | 3.9 7.9 12.0 | 35.5 50.7 56.2 | 40.0 52.0 57.2 | 5.6 10.6 14.9 | 10.6 23.6 32.2
""", ("bike", "book", "cereal_box", "chair", "laptop"))

# Table 4 (appendix): keypoint counts, shoe, no retraining.
TABLE4 = _rows("""
SP (1024) + SG | 11.0 22.2 31.6
SP (2048) + SG | 11.4 22.6 31.3
SP (4096) + SG | 10.7 21.6 30.6
SP (1024) + LFM-3D | 14.3 29.3 40.2
SP (2048) + LFM-3D | 15.5 30.6 42.3
SP (4096) + LFM-3D | 13.9 28.7 39.6
""", ("shoe",))

# Fig. 4 (GSO renders, shoe, NOCS): the two numbers the text reports, in percent.
FIG4 = {
    "shoe": {"recall_gain_over_finetuned": 6.2, "finetuned_max_recall": 44.3,
             "precision_gain_at_finetuned_max_recall": 28.9},
}

# NOCS regression error on unseen synthetic shoes (Sec. 4.2), cm.
NOCS_ERROR_CM = 1.4

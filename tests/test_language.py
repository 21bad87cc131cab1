"""BLEU-4 / ROUGE-L with pycocoevalcap conventions on hand-computed sentences, cross-checked against nltk and
rouge-score where they agree; intent accuracy."""

import math

import numpy as np
import pytest
from nltk.translate.bleu_score import corpus_bleu as nltk_corpus_bleu
from rouge_score import rouge_scorer

from mindvla_jax.metrics import language as L


def test_tokenizer_lowercases_and_drops_punctuation():
    assert L.tokenize("The car, (white) stopped... Isn't it?") == ["the", "car", "white", "stopped", "is",
                                                                   "n't", "it"]


def test_identical_sentences_score_one():
    hyp = ["the ego vehicle should slow down for the pedestrian", "turn left at the next intersection"]
    assert L.bleu4(hyp, hyp) == pytest.approx(1.0, abs=1e-9)
    assert L.mean_rouge_l(hyp, hyp) == pytest.approx(1.0)


def test_bleu_by_hand():
    # p1..p4 = 4/5, 3/4, 2/3, 1/2, no brevity penalty
    assert L.bleu4(["a b c d e"], ["a b c d f"]) == pytest.approx((4 / 5 * 3 / 4 * 2 / 3 * 1 / 2) ** 0.25)
    # all n-grams match, 4 tokens against 6: BP = exp(1 - 6/4)
    assert L.bleu4(["a b c d"], ["a b c d e f"]) == pytest.approx(math.exp(1 - 6 / 4))
    # corpus level: counts are summed before the precisions are taken
    expected = math.exp(1 - 11 / 9) * (8 / 9 * 6 / 7 * 4 / 5 * 2 / 3) ** 0.25
    assert L.bleu4(["a b c d e", "a b c d"], ["a b c d f", "a b c d e f"]) == pytest.approx(expected)
    assert L.bleu4(["a b c d e"], ["a b c d f"]) != pytest.approx(1.0)


def test_bleu_closest_reference_length_breaks_ties_to_the_shorter():
    # refs of 3 and 5 tokens are both 1 away from the 4-token hypothesis; the shorter (3) gives no penalty
    assert L.bleu4(["a b c d"], [["a b c", "a b c d e"]]) == pytest.approx(1.0, abs=1e-9)
    assert L.bleu4(["a b c d"], [["x a b c d e"]]) == pytest.approx(math.exp(1 - 6 / 4))


@pytest.mark.filterwarnings("ignore:\\nThe hypothesis contains 0 counts")
def test_bleu_matches_nltk_where_they_agree_and_documents_where_not():
    hyps = ["the car in front is braking hard", "a cyclist is crossing from the right side",
            "keep the lane and follow the truck"]
    refs = [["the car in front is braking", "the lead car brakes hard"],
            ["a cyclist is crossing from the right"], ["follow the truck and keep the lane"]]
    ours = L.corpus_bleu(hyps, refs)
    for n in (1, 2, 3, 4):
        w = tuple([1.0 / n] * n)
        theirs = nltk_corpus_bleu([[L.tokenize(r) for r in rs] for rs in refs], [L.tokenize(h) for h in hyps],
                                  weights=w)
        assert ours[n - 1] == pytest.approx(theirs, rel=1e-6)
    # no 4-gram match at all: pycocoevalcap's epsilons leave a small positive number, nltk ~0
    ours = L.bleu4(["a b c d e"], ["a b c x e"])
    assert 0 < ours < 1e-3 and nltk_corpus_bleu([["a b c x e".split()]], ["a b c d e".split()]) < 1e-50
    # a hypothesis shorter than 4 tokens: pycocoevalcap counts no 4-grams for it, nltk counts one
    hyps, refs = ["a b c d e", "a b"], ["a b c d e", "a b"]
    assert L.bleu4(hyps, refs) == pytest.approx(1.0, abs=1e-9)
    nltk = nltk_corpus_bleu([[r.split()] for r in refs], [h.split() for h in hyps])
    assert nltk == pytest.approx((1 * 1 * 3 / 4 * 2 / 3) ** 0.25)    # phantom tri- and 4-gram of "a b"


def test_rouge_l_by_hand():
    # LCS("the cat sat on mat", "the cat is on the mat") = "the cat on mat" = 4: P = 4/5, R = 4/6
    p, r, b2 = 4 / 5, 4 / 6, 1.2 ** 2
    assert L.rouge_l("the cat sat on mat", "the cat is on the mat") == pytest.approx(
        (1 + b2) * p * r / (r + b2 * p))
    assert L.rouge_l("completely different words", "the cat is on the mat") == 0.0
    assert L.rouge_l("", "the cat") == 0.0


def test_rouge_l_multi_reference_maximises_p_and_r_separately():
    # ref 1: P = 2/4, R = 1; ref 2: P = 1, R = 4/8. pycocoevalcap takes P = R = 1 -> F = 1.
    assert L.rouge_l("a b c d", ["a b", "a b c d e f g h"]) == pytest.approx(1.0)
    assert L.mean_rouge_l(["a b c d", "a b"], [["a b", "a b c d e f g h"], "a b c d"]) == pytest.approx(
        (1.0 + (1 + 1.44) * 1.0 * 0.5 / (0.5 + 1.44)) / 2)


def test_rouge_l_precision_recall_agree_with_rouge_score():
    scorer = rouge_scorer.RougeScorer(["rougeL"], use_stemmer=False)
    pairs = [("the truck is parked on the right", "a truck parked on the right side"),
             ("slow down the light is red", "the traffic light is red so slow down")]
    for hyp, ref in pairs:
        s = scorer.score(ref, hyp)["rougeL"]
        assert L.rouge_l(hyp, ref, beta=1.0) == pytest.approx(s.fmeasure)
        p, r = s.precision, s.recall
        assert L.rouge_l(hyp, ref) == pytest.approx((1 + 1.44) * p * r / (r + 1.44 * p))


def test_intent_accuracy_ignores_labels_and_masks():
    pred, gt = np.array([1, 2, 3, 1]), np.array([1, 2, 0, 3])
    assert L.intent_accuracy(pred, gt, ignore=(0,)) == pytest.approx(2 / 3)
    assert L.intent_accuracy(pred, gt) == pytest.approx(2 / 4)
    assert L.intent_accuracy(pred, gt, ignore=(0,), mask=[False, True, True, True]) == pytest.approx(1 / 2)
    names = np.array(["u_turn", "yielding", "starting"])
    assert L.intent_accuracy(names, np.array(["u_turn", "waiting", "starting"])) == pytest.approx(2 / 3)
    assert math.isnan(L.intent_accuracy(pred, np.zeros(4, int), ignore=(0,)))
    np.testing.assert_array_equal(L.intent_confusion(pred, gt, 4).sum(0), [0, 2, 1, 1])


# ------------------------------------------------------------------------ PTB periods, answer words, N
def test_periods_inside_an_answer_split_like_ptblexer():
    # nltk alone keeps "down." (it splits only the string's last period); PTBLexer splits every word's period
    assert L.tokenize("Slow down. The light is red.") == ["slow", "down", "the", "light", "is", "red"]
    assert L.tokenize("Keep left.Then stop.") == ["keep", "left.then", "stop"]     # no space: one PTB word
    # abbreviations keep their period (single letters, acronyms, the lexer's lists); numbers keep theirs
    assert L.tokenize("Mr. Smith parks on St. James at 3.5 m. e.g. in lane b.") == [
        "mr.", "smith", "parks", "on", "st.", "james", "at", "3.5", "m.", "e.g.", "in", "lane", "b."]
    assert L.tokenize("Yield to the u.s. mail truck, then go.") == ["yield", "to", "the", "u.s.", "mail", "truck",
                                                                   "then", "go"]
    # so a two-sentence answer matches its reference word for word
    assert L.bleu4(["slow down. the light is red."], ["slow down the light is red"]) == pytest.approx(1.0, abs=1e-9)


def test_language_metrics_score_answer_words_not_the_intent_token():
    hyp, ref = ["<|intent_right|> turn right"], ["<|intent_left|> turn left"]
    out = L.language_metrics(hyp, ref)
    # p1 = 1/2, p2..p4 = pycocoevalcap's epsilons: (1/2 * 1e-15 / 1 * 1e-15 / 1e-9 * 1e-15 / 1e-9) ** (1/4)
    assert out["bleu4"] == pytest.approx((0.5 * 1e-15 * 1e-6 * 1e-6) ** 0.25, rel=1e-6)
    assert out["bleu4"] < 1e-6 and out["rouge_l"] == pytest.approx(0.5)
    assert L.bleu4(hyp, ref) != pytest.approx(out["bleu4"], rel=0.5)              # the token pieces count
    # the same words under different intents score 1: the intent is intent accuracy's business
    same = L.language_metrics(["<|intent_left|> slow down for the cyclist"],
                              ["<|intent_straight|> slow down for the cyclist"])
    assert same["bleu4"] == pytest.approx(1.0, abs=1e-9) and same["rouge_l"] == pytest.approx(1.0)
    assert L.answer_words("<|intent_left|>turn left <|im_end|>") == "turn left"


def test_frames_without_a_reference_are_left_out_and_counted():
    hyps = ["<|intent_left|> turn left at the light", "<|intent_straight|> anything at all", "a b c", "x y z w"]
    refs = ["<|intent_left|> turn left at the light", "", "<|intent_straight|>", ["", "x y z w"]]
    out = L.language_metrics(hyps, refs)
    assert out["num_language"] == 2 and out["num_no_reference"] == 2
    assert out["bleu4"] == pytest.approx(1.0, abs=1e-9) and out["rouge_l"] == pytest.approx(1.0)
    # scoring the empty references would have dragged ROUGE-L down to 1/2
    none = L.language_metrics(["a"], [""])
    assert math.isnan(none["bleu4"]) and math.isnan(none["rouge_l"]) and none["num_no_reference"] == 1
    with pytest.raises(ValueError, match="2 hypotheses but 1"):
        L.language_metrics(["a", "b"], ["a"])

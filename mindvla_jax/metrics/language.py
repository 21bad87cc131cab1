"""Language metrics for the VQA answer head (the paper's "L B/R") and intent accuracy.

BLEU-4 and ROUGE-L follow pycocoevalcap, the scorer behind the COCO caption evaluation that driving VQA
benchmarks (DriveLM and others) report:

- Tokenisation. pycocoevalcap runs the Stanford PTBTokenizer (Java) with ``-lowerCase`` and drops the
  punctuation tokens ``'' ' `` ` -LRB- -RRB- -LCB- -RCB- . ? ! , : - -- ... ;``. We run nltk's
  ``TreebankWordTokenizer`` (a Python port of the same PTB rules, no data download), lowercase, and drop the
  same tokens plus the raw brackets (the Java tokenizer spells them -LRB- etc. before dropping them).
  Periods follow the Java lexer, not nltk: nltk's port assumes one sentence per string and splits only the
  *final* period, so "slow down. the light is red." would keep a token "down." that never matches "down".
  Stanford's PTBLexer splits a period off every word it ends (a period *inside* a token, as in "3.5" or
  "e.g", stays) except after an abbreviation: a single letter ("b."), an acronym ("u.s.", "a.m."), or one
  of its listed abbreviations ("mr.", "st.", "etc.", ...), which keep their period. :func:`tokenize` does
  the same (:data:`ABBREVIATIONS` holds the caseless part of the lexer's lists). Rare differences remain on
  exotic input (URLs, unicode quotes, "word.," before in-sentence punctuation).
- Answer words only (:func:`answer_words`, :func:`language_metrics`). A model answer begins with its intent
  token (``<|intent_left|> turn left``); that token is scored as intent accuracy, not as words: left in, it
  tokenises to several matching pieces ("<", "|intent_left|", ">", ...) that inflate BLEU ("turn right"
  against "turn left" scores BLEU-4 0.67 with the tokens, 1.5e-7 without). Special tokens ``<|...|>`` are
  removed before tokenisation. A frame whose reference has no answer words is not scored (a hypothesis
  scored against nothing measures nothing) and is counted as ``num_no_reference``.
- BLEU-4 (:func:`corpus_bleu`) is *corpus*-level: clipped n-gram matches and hypothesis n-gram counts are
  summed over the corpus, the brevity penalty uses the sum of the per-sentence "closest" reference lengths
  (ties -> the shorter), and there is no smoothing; precisions are ``(matches + 1e-15) / (count + 1e-9)``
  as pycocoevalcap writes them, so a corpus without any 4-gram match scores ~0, not exactly 0.
  nltk's ``corpus_bleu`` agrees up to those epsilons except in one place, which is why it is not used here:
  it counts ``max(1, #n-grams)`` per hypothesis, so every hypothesis shorter than n adds a phantom n-gram to
  the denominator and lowers the score (pycocoevalcap adds 0). The tests pin both facts.
- ROUGE-L (:func:`rouge_l`) is sentence-level and averaged over the corpus (:func:`mean_rouge_l`). With
  several references, precision and recall are each maximised over the references *separately* (they may
  come from different references), then F = (1 + b^2) P R / (R + b^2 P) with b = 1.2; 0 if P or R is 0.
  rouge-score's ``rougeL`` differs in three ways: F uses b = 1, multiple references pick the single reference
  with the best F, and its tokenizer keeps only [a-z0-9] runs. Its P and R equal ours for one reference on
  plain lowercase words (tested).
"""

from __future__ import annotations

import math
import re
from collections import Counter
from typing import Sequence

import numpy as np

_PUNCTUATION = frozenset(["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":",
                          "-", "--", "...", ";", "(", ")", "[", "]", "{", "}", "-lrb-", "-rrb-", "-lcb-",
                          "-rcb-", "-lsb-", "-rsb-"])
_TINY, _SMALL = 1e-15, 1e-9    # pycocoevalcap's guards against empty counts

_tokenizer = None

# Abbreviations that keep their period in Stanford's PTBLexer (its ABBREV1 / ABBREV2 lists, lowercased; the
# entries it matches case-sensitively because they are also common words -- "Ill.", "Mass.", "Miss.",
# "Ore.", "Wash.", "Ark." -- are left out, as a lowercased answer would not match them either).
ABBREVIATIONS = frozenset("""
    jan feb mar apr jun jul aug sep sept oct nov dec mon tue tues wed thu thurs fri
    ala ariz calif colo conn dak del fla ga ind kan kans ky la md mich minn mo mont neb nev okla pa penn tenn tex
    va vt wis wisc wyo
    inc co cos corp pty ptys pte ptes ltd plc rt bancorp dept bhd assn univ intl sys tel est ext sq
    jr sr bros ed.d ph.d blvd rd esq etc al seq
    mr mrs ms drs dr prof profs sen sens rep reps atty attys lt col gen messrs gov govs adm rev maj sgt cpl pvt
    capt st ste ave pres lieut hon brig cmdr comdr pfc spc supt supts det mt ft adj adv asst assoc ens insp mlle
    mme msgr sfc vs alex wm jos cie a.k.a cf treas ph invt elec natl mfg mtg""".split())
_ACRONYM = re.compile(r"[a-z](\.[a-z])+")
# Special tokens of the answer format (the intent token ``<|intent_left|>``, any ``<|...|>``).
_SPECIAL_TOKEN = re.compile(r"<\|[^|<>\s]*\|>")


def _keeps_period(word: str) -> bool:
    """Whether PTBLexer keeps the trailing period of ``word`` + "." (an abbreviation) instead of splitting it."""
    return len(word) == 1 and word.isalpha() or bool(_ACRONYM.fullmatch(word)) or word in ABBREVIATIONS


def tokenize(text: str) -> list[str]:
    """PTB-style tokens, lowercased, punctuation dropped (pycocoevalcap's preprocessing).

    "Slow down. The light is red." -> [slow, down, the, light, is, red]; "mr. smith at 3.5 m." -> [mr., smith,
    at, 3.5, m.] (abbreviations keep their period, as in PTBLexer; see the module doc)."""
    global _tokenizer
    if _tokenizer is None:
        from nltk.tokenize import TreebankWordTokenizer
        _tokenizer = TreebankWordTokenizer()
    # nltk splits only the last period of the string; a trailing " ." makes every word's period internal
    # (the sentinel itself is dropped as punctuation), so one rule below decides them all.
    out = []
    for w in _tokenizer.tokenize(text.replace("\n", " ").lower() + " ."):
        if len(w) > 1 and w.endswith(".") and not w.endswith("..") and not _keeps_period(w[:-1]):
            w = w[:-1]
        if w not in _PUNCTUATION:
            out.append(w)
    return out


def answer_words(text: str) -> str:
    """The answer without its special tokens (the leading intent token, any ``<|...|>``): the words that the
    language metrics score (module doc)."""
    return " ".join(_SPECIAL_TOKEN.sub(" ", text).split())


def _as_refs(refs) -> list[list[str]]:
    out = []
    for r in refs:
        rs = [r] if isinstance(r, str) else list(r)
        if not rs:
            raise ValueError("language metrics: every hypothesis needs at least one reference")
        out.append(rs)
    return out


def _ngrams(tokens: Sequence[str], n: int) -> Counter:
    return Counter(tuple(tokens[i:i + n]) for i in range(len(tokens) - n + 1))


def bleu_counts(hypotheses: Sequence[str], references: Sequence[str | Sequence[str]], *, n: int = 4,
                tokenized: bool = False) -> np.ndarray:
    """Per-frame sufficient statistics of corpus BLEU-1..n, ``[F, 2 + 2 n]``: hypothesis length, closest
    reference length (ties -> the shorter), clipped matches of each order, hypothesis n-grams of each order.

    Why: corpus BLEU is not a mean of sentence scores, it is a function of these counts summed over the
    corpus (:func:`bleu_from_counts`). Keeping them per frame lets any frame subset (a probe, a question type)
    and every bootstrap replicate (:meth:`mindvla_jax.metrics.bootstrap.Resampler.ratio`) be scored by summing
    rows, without re-tokenising."""
    if len(hypotheses) != len(references):
        raise ValueError(f"bleu_counts: {len(hypotheses)} hypotheses but {len(references)} reference sets")
    if tokenized:
        hyps = [list(h) for h in hypotheses]
        refs = [[list(r) for r in rs] for rs in references]
    else:
        hyps = [tokenize(h) for h in hypotheses]
        refs = [[tokenize(r) for r in rs] for rs in _as_refs(references)]
    out = np.zeros((len(hyps), 2 + 2 * n), np.float64)
    for i, (h, rs) in enumerate(zip(hyps, refs)):
        out[i, 0] = len(h)
        out[i, 1] = min((abs(len(r) - len(h)), len(r)) for r in rs)[1]
        for k in range(1, n + 1):
            counts = _ngrams(h, k)
            max_ref = Counter()
            for r in rs:
                max_ref |= _ngrams(r, k)
            out[i, 1 + k] = sum(min(c, max_ref[g]) for g, c in counts.items())
            out[i, 1 + n + k] = max(0, len(h) - k + 1)
    return out


def bleu_from_counts(totals, *, n: int = 4) -> list[float]:
    """Corpus BLEU-1..n from summed :func:`bleu_counts` rows ``[2 + 2 n]`` (pycocoevalcap's epsilons and
    brevity penalty, module doc)."""
    t = np.asarray(totals, np.float64).reshape(-1)
    if t.shape[0] != 2 + 2 * n:
        raise ValueError(f"bleu_from_counts: expected {2 + 2 * n} totals for BLEU-{n}, got {t.shape[0]}")
    ratio = (t[0] + _TINY) / (t[1] + _SMALL)
    bp = math.exp(1 - 1 / ratio) if ratio < 1 else 1.0
    scores, prod = [], 1.0
    for k in range(n):
        prod *= (t[2 + k] + _TINY) / (t[2 + n + k] + _SMALL)
        scores.append(bp * prod ** (1.0 / (k + 1)))
    return scores


def corpus_bleu(hypotheses: Sequence[str], references: Sequence[str | Sequence[str]], *, n: int = 4,
                tokenized: bool = False) -> list[float]:
    """Corpus BLEU-1..n, pycocoevalcap semantics (module doc). ``references[i]`` is one string or a list.

    ``tokenized``: inputs are already token lists (hypotheses[i] a list, references[i] a list of lists).
    Returns [BLEU-1, ..., BLEU-n]: :func:`bleu_from_counts` of the summed :func:`bleu_counts`.
    """
    counts = bleu_counts(hypotheses, references, n=n, tokenized=tokenized)
    return bleu_from_counts(counts.sum(0), n=n)


def bleu4(hypotheses: Sequence[str], references: Sequence[str | Sequence[str]]) -> float:
    """Corpus BLEU-4 (pycocoevalcap's Bleu_4)."""
    return corpus_bleu(hypotheses, references, n=4)[3]


def _lcs(a: Sequence[str], b: Sequence[str]) -> int:
    if len(a) < len(b):
        a, b = b, a
    prev = [0] * (len(b) + 1)
    for x in a:
        cur = [0]
        for j, y in enumerate(b):
            cur.append(prev[j] + 1 if x == y else max(prev[j + 1], cur[j]))
        prev = cur
    return prev[-1]


def rouge_l(hypothesis: str | Sequence[str], references: str | Sequence, *, beta: float = 1.2,
            tokenized: bool = False) -> float:
    """Sentence ROUGE-L F-measure (pycocoevalcap: beta 1.2, P and R maximised over references separately)."""
    if tokenized:
        h = list(hypothesis)
        rs = [list(r) for r in references]
    else:
        h = tokenize(hypothesis)
        rs = [tokenize(r) for r in _as_refs([references])[0]]
    if not rs:
        raise ValueError("rouge_l: no reference")
    if not h:
        return 0.0
    lcs = [_lcs(r, h) for r in rs]
    p = max(l / len(h) for l in lcs)
    r = max(l / len(ref) if ref else 0.0 for l, ref in zip(lcs, rs))
    if p == 0 or r == 0:
        return 0.0
    return (1 + beta ** 2) * p * r / (r + beta ** 2 * p)


def mean_rouge_l(hypotheses: Sequence[str], references: Sequence[str | Sequence[str]], *,
                 beta: float = 1.2) -> float:
    """Corpus ROUGE-L: the mean of sentence scores (pycocoevalcap's ROUGE_L)."""
    if len(hypotheses) != len(references):
        raise ValueError(f"mean_rouge_l: {len(hypotheses)} hypotheses but {len(references)} reference sets")
    if not hypotheses:
        return float("nan")
    refs = _as_refs(references)
    return float(np.mean([rouge_l(h, r, beta=beta) for h, r in zip(hypotheses, refs)]))


def language_frames(hypotheses: Sequence[str], references: Sequence[str | Sequence[str]]) -> dict:
    """Per-frame language statistics on answer words: ``scored`` [F] (the reference has answer words),
    ``bleu_counts`` [F, 10] (:func:`bleu_counts`, zero rows where not scored), ``rouge_l`` [F] (NaN where not
    scored). :func:`language_metrics` is their corpus summary; a bootstrap or a subset sums the same rows."""
    if len(hypotheses) != len(references):
        raise ValueError(f"language_metrics: {len(hypotheses)} hypotheses but {len(references)} reference sets")
    f = len(hypotheses)
    scored = np.zeros(f, bool)
    counts = np.zeros((f, 10), np.float64)
    rouge = np.full(f, np.nan)
    for i, (h, rs) in enumerate(zip(hypotheses, references)):
        rs = [answer_words(r) for r in ([rs] if isinstance(rs, str) else list(rs))]
        toks = [tokenize(r) for r in rs]
        toks = [t for t in toks if t]
        if not toks:
            continue
        hyp = tokenize(answer_words(h or ""))
        scored[i] = True
        counts[i] = bleu_counts([hyp], [toks], tokenized=True)[0]
        rouge[i] = rouge_l(hyp, toks, tokenized=True)
    return {"scored": scored, "bleu_counts": counts, "rouge_l": rouge}


def language_metrics(hypotheses: Sequence[str], references: Sequence[str | Sequence[str]]) -> dict:
    """BLEU-4 and ROUGE-L of answers on their words only, over the frames that have a reference.

    Special tokens (the intent token) are removed from hypotheses and references (:func:`answer_words`); a
    frame whose references are all empty after that is left out. Returns ``bleu4``, ``rouge_l`` (NaN when no
    frame is left), ``num_language`` (frames scored) and ``num_no_reference`` (frames left out)."""
    per = language_frames(hypotheses, references)
    m = per["scored"]
    n = int(m.sum())
    return {"bleu4": bleu_from_counts(per["bleu_counts"][m].sum(0))[3] if n else float("nan"),
            "rouge_l": float(per["rouge_l"][m].mean()) if n else float("nan"),
            "num_language": n, "num_no_reference": len(m) - n}


def intent_accuracy(pred, gt, ignore: Sequence = (), mask=None) -> float:
    """Share of frames whose predicted intent equals the label, over frames whose label is not in ``ignore``
    (e.g. ``ignore=(0,)`` for WOD's UNKNOWN) and where ``mask`` is True. Works for the 3-class WOD intents and
    the 20-class MindLabel vocabulary alike (ids or names). NaN when no frame counts."""
    pred = np.asarray(pred).reshape(-1)
    gt = np.asarray(gt).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"intent_accuracy: {pred.shape[0]} predictions but {gt.shape[0]} labels")
    keep = ~np.isin(gt, np.asarray(list(ignore), dtype=gt.dtype)) if len(ignore) else np.ones(len(gt), bool)
    if mask is not None:
        keep &= np.asarray(mask, bool).reshape(-1)
    return float(np.mean(pred[keep] == gt[keep])) if keep.any() else float("nan")


def intent_confusion(pred, gt, num_classes: int) -> np.ndarray:
    """[num_classes, num_classes] counts, rows = label, columns = prediction (integer ids)."""
    pred = np.asarray(pred, np.int64).reshape(-1)
    gt = np.asarray(gt, np.int64).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"intent_confusion: {pred.shape[0]} predictions but {gt.shape[0]} labels")
    if pred.size and (min(pred.min(), gt.min()) < 0 or max(pred.max(), gt.max()) >= num_classes):
        raise ValueError(f"intent_confusion: ids must lie in [0, {num_classes})")
    out = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(out, (gt, pred), 1)
    return out

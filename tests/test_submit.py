"""Submission building blocks without a model: the coverage check that runs before writing, the archive
round trip and its verification, and the accepted ``num_model_parameters`` forms."""

import dataclasses
import io
import tarfile

import numpy as np
import pytest

from mindvla_jax.data.protos import end_to_end_driving_submission_pb2 as sub_pb2
from mindvla_jax.data.submission import (SubmissionError, SubmissionInfo, check_coverage, format_num_parameters,
                                         parse_num_model_parameters, read_submission, verify_submission,
                                         write_submission)

INFO = SubmissionInfo(account_name="me@example.com", unique_method_name="mindvla-jax",
                      uses_public_model_pretraining=False, num_model_parameters="1.5M", authors=("A",))
NAMES = [f"seq{i}-{j:03d}" for i in range(2) for j in range(5)]


def _preds(names=NAMES, seed=0):
    rng = np.random.default_rng(seed)
    return {n: rng.normal(scale=10.0, size=(20, 2)) for n in names}


def test_coverage_accepts_exactly_once_and_names_what_is_wrong():
    check_coverage(NAMES, list(reversed(NAMES)))
    with pytest.raises(SubmissionError, match=r"1 frame\(s\) predicted more than once: 'seq0-002'"):
        check_coverage(NAMES, NAMES + ["seq0-002"])
    with pytest.raises(SubmissionError, match=r"2 of 10 frame\(s\) not predicted: 'seq1-000', 'seq1-004'"):
        check_coverage(NAMES, [n for n in NAMES if n not in ("seq1-000", "seq1-004")])
    with pytest.raises(SubmissionError, match=r"1 predicted frame\(s\) not in the split: 'train-007'"):
        check_coverage(NAMES, NAMES + ["train-007"])
    with pytest.raises(SubmissionError, match="occur twice in the split itself"):
        check_coverage(NAMES + NAMES[:1], NAMES)
    many = [f"x-{i}" for i in range(9)]
    with pytest.raises(SubmissionError, match="and 4 more"):
        check_coverage(NAMES + many, NAMES)


def test_archive_round_trips_and_verifies(tmp_path):
    preds = _preds()
    path = tmp_path / "sub.tar.gz"
    members = write_submission(path, preds, INFO, num_shards=3)
    assert members == [f"sub.binproto-{i:05d}-of-00003" for i in range(3)]
    out = verify_submission(path, preds, INFO)
    assert out["frames"] == 10 and out["shards"] == 3
    # each shard parses with the protos on its own, carries the metadata and a slice of the frames
    seen = []
    with tarfile.open(path, "r:gz") as tar:
        for m in tar.getmembers():
            msg = sub_pb2.E2EDChallengeSubmission.FromString(tar.extractfile(m).read())
            assert msg.submission_type == sub_pb2.E2EDChallengeSubmission.E2ED_SUBMISSION
            assert msg.num_model_parameters == "1.5M" and not msg.uses_public_model_pretraining
            assert msg.HasField("uses_public_model_pretraining")
            seen += [p.frame_name for p in msg.predictions]
            assert all(len(p.trajectory.pos_x) == len(p.trajectory.pos_y) == 20 for p in msg.predictions)
    assert sorted(seen) == sorted(NAMES)
    # what verification catches: another frame set, other values, other metadata
    with pytest.raises(SubmissionError, match="not predicted: 'seq9-000'"):
        verify_submission(path, {**preds, "seq9-000": np.zeros((20, 2))}, INFO)
    moved = dict(preds, **{NAMES[3]: preds[NAMES[3]] + 0.01})
    with pytest.raises(SubmissionError, match=f"frame '{NAMES[3]}' reads back as a different trajectory"):
        verify_submission(path, moved, INFO)
    with pytest.raises(SubmissionError, match="metadata"):
        verify_submission(path, preds, dataclasses.replace(INFO, unique_method_name="other"))


def test_a_frame_twice_across_shards_is_caught_on_reading(tmp_path):
    path = tmp_path / "dup.tar.gz"
    with tarfile.open(path, "w:gz") as tar:
        for s in range(2):
            msg = sub_pb2.E2EDChallengeSubmission(submission_type=1, account_name="a", unique_method_name="m",
                                                  num_model_parameters="2B")
            p = msg.predictions.add(frame_name="seq0-000")
            p.trajectory.pos_x.extend([0.0] * 20)
            p.trajectory.pos_y.extend([0.0] * 20)
            data = msg.SerializeToString()
            ti = tarfile.TarInfo(f"dup.binproto-{s:05d}-of-00002")
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
    with pytest.raises(SubmissionError, match="'seq0-000' predicted twice"):
        read_submission(path)


def test_non_finite_or_misshaped_trajectories_are_refused(tmp_path):
    bad = _preds()
    bad[NAMES[0]] = bad[NAMES[0]].copy()
    bad[NAMES[0]][7, 1] = np.nan
    with pytest.raises(SubmissionError, match=f"frame '{NAMES[0]}': trajectory contains NaN"):
        write_submission(tmp_path / "x.tar.gz", bad, INFO)
    with pytest.raises(SubmissionError, match=r"shape \[20, 3\]"):
        write_submission(tmp_path / "x.tar.gz", {"a-1": np.zeros((20, 3))}, INFO)
    assert not (tmp_path / "x.tar.gz").exists()


@pytest.mark.parametrize("given, stored", [("2B", "2B"), ("1.5M", "1.5M"), ("300K", "300K"), ("300k", "300K"),
                                           ("2 B", "2B"), ("0.6B", "0.6B"), ("1T", "1T"), ("2130000000", "2130000000"),
                                           (2130000000, "2130000000"), (" 42 ", "42")])
def test_num_model_parameters_accepts_the_tutorial_forms(given, stored):
    assert parse_num_model_parameters(given) == stored
    dataclasses.replace(INFO, num_model_parameters=stored).validate()


@pytest.mark.parametrize("given", ["2 billion", "2e9", "-3M", "1.5", "B", "", "2BB", "1,5M", True, -1])
def test_num_model_parameters_rejects_other_forms(given):
    with pytest.raises(SubmissionError, match="num_model_parameters"):
        parse_num_model_parameters(given)


def test_parameter_counts_format_with_three_significant_digits():
    assert [format_num_parameters(n) for n in (2_127_532_032, 150_000, 999, 1_500_000, 1_000, 12_345)] == \
        ["2.13B", "150K", "999", "1.5M", "1K", "12.3K"]
    for n in (2_127_532_032, 150_000, 999):
        parse_num_model_parameters(format_num_parameters(n))

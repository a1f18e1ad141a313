"""``--labels`` reads the same for every palpate verb: ``1,2``, ``1 2``, ``1, 2`` (issue 21, item 6)."""

from __future__ import annotations

import numpy as np
import pytest

from palpate import cli, demo, launch
from palpate.options import parse_labels

SPELLINGS = [["1,2"], ["1", "2"], ["1,", "2"], ["1, 2"], ["1", ",2"], ["1 ,", "2,"]]
VERB_PARSERS = {"build": lambda: cli._parser(), "up": launch._parser, "demo": demo._parser}


@pytest.mark.parametrize("words", SPELLINGS)
def test_every_spelling_gives_the_same_labels(words):
    assert parse_labels(words) == [1, 2]


def test_one_label_duplicates_and_order():
    assert parse_labels("205") == [205]
    assert parse_labels(["600", "205,600"]) == [600, 205]


@pytest.mark.parametrize("text", ["", ",", " , ", "a,b", "1,x", "1.5", "2;3"])
def test_bad_lists_are_refused_with_the_reason(text):
    with pytest.raises(ValueError, match="integers separated by commas or spaces"):
        parse_labels(text)


def _parse(verb: str, words: list[str]):
    prefix = ["build", "phantom", "-o", "m.npz"] if verb == "build" else []
    return VERB_PARSERS[verb]().parse_args([*prefix, "--labels", *words])


@pytest.mark.parametrize("verb", sorted(VERB_PARSERS))
@pytest.mark.parametrize("words", SPELLINGS)
def test_each_verb_parses_each_spelling(verb, words):
    assert _parse(verb, words).labels == [1, 2]


@pytest.mark.parametrize("verb", sorted(VERB_PARSERS))
def test_each_verb_refuses_a_bad_list_as_a_usage_error(verb, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _parse(verb, ["1,a"])
    assert exit_info.value.code == 2
    assert "--labels" in capsys.readouterr().err


def test_the_readme_line_reaches_the_builder():
    args = launch._parser().parse_args(["--input", "heart.nii.gz", "--labels", "1,2"])
    assert launch._overrides(args, ["builder", "sim"])["builder"]["labels"] == [1, 2]


def test_build_with_comma_and_space_builds_both_labels(tmp_path):
    labels = np.zeros((16, 16, 16), np.int16)
    labels[3:8, 3:13, 3:13] = 1
    labels[8:13, 3:13, 3:13] = 2
    source = tmp_path / "two.npy"
    np.save(source, labels)
    out = tmp_path / "m.npz"
    assert cli.main(["build", str(source), "--spacing", "1,1,1", "--labels", "1,", "2", "--particles", "40",
                     "-o", str(out)]) == 0
    with np.load(out) as npz:
        assert set(np.unique(npz["voxel_label"]).tolist()) == {1, 2}
        assert npz["voxels"].shape[0] == 10 * 10 * 10

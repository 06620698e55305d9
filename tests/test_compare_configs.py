"""bench.compare_configs: variants on the same seeds and starts, compared seed by seed."""
import pytest

from bench.compare_configs import compare, markdown


@pytest.fixture(scope="module")
def rows():
    variants = {"paper": {}, "same": {"preset": "paper"}, "lam0.3": {"sarsa": {"lam": 0.3}}}
    return compare(variants, seeds=3, workers=2, quiet=True, against={"lam0.3": "same"})


def test_every_variant_has_the_same_seeds_and_its_baseline(rows):
    assert [r["seed_list"] for r in rows] == [[0, 1, 2]] * 3
    assert [r["vs"] for r in rows] == [None, "paper", "same"]
    assert all(r["test_heading"] == "floor" and len(r["success"]) == 3 for r in rows)


def test_the_same_configuration_twice_is_no_difference(rows):
    paper, same, lam = rows
    assert same["success"] == paper["success"]  # seeded runs repeat exactly
    assert same["paired"]["diff"] == 0 and same["paired"]["p"] == 1.0 and same["paired"]["verdict"] == "not shown"
    assert lam["success"] != same["success"] and 0 < lam["paired"]["p"] <= 1
    assert lam["paired"]["p_holm"] == pytest.approx(min(1.0, 2 * lam["paired"]["p"]))  # 2 comparisons


def test_markdown_table(rows):
    text = markdown(rows)
    assert text.splitlines()[0].startswith("| name | seeds | episodes | success %, mean [95% CI] | sample SD |")
    assert "| baseline |" in text and "| paper | +0.00 [+0.00, +0.00] | 1.000 | 1.000 | not shown |" in text


def test_unknown_baseline_is_an_error():
    with pytest.raises(ValueError, match="unknown variant"):
        compare({"a": {}}, seeds=2, baseline="b", quiet=True)

import pytest

from scr_ft.errors import ClipSkipped
from scr_ft.sampling import clip_rng, sample_positions, window_bounds


@pytest.mark.parametrize("n,expected", [(9, (3, 6)), (10, (3, 7)), (12, (4, 8)), (300, (100, 200)), (13, (4, 9))])
def test_middle_third(n, expected):
    assert window_bounds(n, "middle_third", 1) == expected


def test_short_windows_widen_symmetrically():
    assert window_bounds(6, "middle_third", 4) == (1, 5)  # [2, 4) grows to 4 frames
    assert window_bounds(3, "middle_third", 4) == (0, 3)  # fewer frames than k: all of them
    assert sample_positions(3, 4, clip_rng(0, "s", "c")) == [0, 1, 2]
    with pytest.raises(ClipSkipped) as err:
        window_bounds(6, "middle_third", 4, short_clip="skip")
    assert err.value.reason == "too_short"


def test_positions_distinct_sorted_inside_window_and_deterministic():
    for clip_id in map(str, range(50)):
        a = sample_positions(120, 4, clip_rng(7, "ssv2", clip_id))
        b = sample_positions(120, 4, clip_rng(7, "ssv2", clip_id))
        assert a == b and a == sorted(set(a)) and len(a) == 4
        assert all(40 <= p < 80 for p in a)
    draws = {tuple(sample_positions(120, 4, clip_rng(7, "ssv2", str(i)))) for i in range(50)}
    assert len(draws) > 40  # different clips get different frames
    assert sample_positions(120, 4, clip_rng(8, "ssv2", "1")) != sample_positions(120, 4, clip_rng(7, "ssv2", "1")) \
        or sample_positions(120, 4, clip_rng(8, "ssv2", "2")) != sample_positions(120, 4, clip_rng(7, "ssv2", "2"))

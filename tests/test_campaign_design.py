"""Campaign designs: axes expanded, grid and Latin-hypercube cells, request paths, cell seeds."""

from __future__ import annotations

import numpy as np
import pytest

from instrument.campaigns.design import (
    Axis,
    axis_values,
    cell_seed,
    count_cells,
    get_path,
    grid_cells,
    latin_hypercube_cells,
    set_path,
)


def test_axis_kinds_give_their_values():
    rng = np.random.default_rng(0)
    assert axis_values(Axis("a", "values", values=(3, "x")), rng) == [3, "x"]
    assert axis_values(Axis("a", "linear", start=0, stop=1, num=5), rng) == [0, 0.25, 0.5, 0.75, 1]
    log = axis_values(Axis("a", "log", start=1e-3, stop=1, num=4), rng)
    assert np.allclose(log, [1e-3, 1e-2, 1e-1, 1])
    seeds = axis_values(Axis("seed", "range", start=10, stop=15), rng)
    assert seeds == [10, 11, 12, 13, 14] and all(isinstance(s, int) for s in seeds)
    draws = axis_values(Axis("a", "random", distribution="loguniform", low=1e-7, high=1e-5,
                             size=200), rng)
    assert len(draws) == 200 and min(draws) >= 1e-7 and max(draws) <= 1e-5
    # log-uniform: about half of the draws below the geometric mean
    assert 0.35 < np.mean(np.array(draws) < 1e-6) < 0.65


def test_grid_is_the_product_first_axis_slowest():
    axes = [Axis("sample.k", "values", values=(0.01, 0.1)), Axis("seed", "range", stop=3)]
    cells = list(grid_cells(axes, np.random.default_rng(0)))
    assert count_cells(axes, "grid", None) == 6 == len(cells)
    assert [c["index"] for c in cells] == list(range(6))
    assert [tuple(c["axes"].values()) for c in cells] == [
        (0.01, 0), (0.01, 1), (0.01, 2), (0.1, 0), (0.1, 1), (0.1, 2)]


def test_latin_hypercube_has_one_cell_per_stratum_of_every_axis():
    n = 20
    axes = [Axis("sample.k", "log", start=1e-3, stop=1.0), Axis("sample.c", "linear", start=0,
                                                                 stop=1.0),
            Axis("noise.angle_std", "random", distribution="uniform", low=0, high=2)]
    cells = list(latin_hypercube_cells(axes, n, np.random.default_rng(3)))
    assert len(cells) == n
    k = np.array([c["axes"]["sample.k"] for c in cells])
    c = np.array([c["axes"]["sample.c"] for c in cells])
    s = np.array([c["axes"]["noise.angle_std"] for c in cells])
    strata_k = np.floor((np.log(k) - np.log(1e-3)) / (np.log(1.0) - np.log(1e-3)) * n)
    assert sorted(strata_k) == list(range(n))
    assert sorted(np.floor(c * n)) == list(range(n))
    assert sorted(np.floor(s / 2 * n)) == list(range(n))
    # the strata of two axes are paired at random, not in order
    assert not np.array_equal(np.argsort(k), np.argsort(c))


def test_latin_hypercube_samples_a_values_axis_among_its_values():
    cells = list(latin_hypercube_cells([Axis("seed", "values", values=(1, 2, 3, 4))], 8,
                                       np.random.default_rng(0)))
    seeds = [c["axes"]["seed"] for c in cells]
    assert sorted(seeds) == [1, 1, 2, 2, 3, 3, 4, 4]


def test_set_path_creates_and_replaces_nested_fields():
    body = {"sample": {"k": 1.0, "c": 2.0}, "noise": None}
    set_path(body, "sample.k", 0.5)
    set_path(body, "noise.angle_std", 1e-7)
    set_path(body, "protocol.excitation.periods", 4)
    assert body == {"sample": {"k": 0.5, "c": 2.0}, "noise": {"angle_std": 1e-7},
                    "protocol": {"excitation": {"periods": 4}}}
    assert get_path(body, "protocol.excitation.periods") == 4
    with pytest.raises(KeyError):
        get_path(body, "sample.k.x")


def test_cell_seeds_are_reproducible_distinct_and_32_bit():
    seeds = [cell_seed(7, i) for i in range(1000)]
    assert seeds == [cell_seed(7, i) for i in range(1000)]
    assert len(set(seeds)) == 1000
    assert all(0 <= s < 2**32 for s in seeds)
    assert cell_seed(8, 0) != cell_seed(7, 0)


def test_a_range_too_fine_to_count_is_counted_as_too_long():
    axis = Axis("seed", "range", start=0, stop=1, step=1e-300)
    assert axis.length > 10**12
    assert count_cells([axis], "grid", None) > 10**12

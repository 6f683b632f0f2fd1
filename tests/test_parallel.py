"""cfu.parallel.Parallel: one settings object for every command that fans out, validated when made."""

import argparse

import pytest

from cfu.errors import UserError
from cfu.parallel import Parallel, default_workers, map_unordered


def _square(x: int) -> int:
    return x * x


@pytest.mark.parametrize("settings", [Parallel(workers=1), Parallel(workers=2)], ids=["in-process", "two-processes"])
def test_every_item_comes_back_once_with_its_result(settings):
    assert sorted(settings.map(_square, range(7))) == [(i, i * i) for i in range(7)]


def test_the_three_settings_are_checked_when_made():
    for bad, what in ((dict(workers=0), "--workers"), (dict(workers=True), "--workers"),
                      (dict(workers=1.5), "--workers"), (dict(backend="dask"), "unknown backend 'dask'"),
                      (dict(ray_address=""), "--ray-address")):
        with pytest.raises(UserError, match=what):
            Parallel(**bad)
    with pytest.raises(UserError, match="unknown backend"):
        list(map_unordered(_square, [1], 1, "threads"))
    assert Parallel().n_workers == default_workers() and Parallel(workers=3).n_workers == 3


def test_the_options_are_the_same_on_every_command_and_read_back():
    p = argparse.ArgumentParser()
    Parallel.add_arguments(p)
    assert Parallel.from_args(p.parse_args([])) == Parallel(default_workers(), "local", None)
    args = p.parse_args(["--workers", "3", "--backend", "ray", "--ray-address", "auto"])
    assert Parallel.from_args(args) == Parallel(3, "ray", "auto")
    with pytest.raises(SystemExit):
        p.parse_args(["--backend", "dask"])

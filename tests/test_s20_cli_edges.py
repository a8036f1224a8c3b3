"""Two edges the CLI fuzz left: a value the flag took that a child of the command, or its
arithmetic, could not; each is refused by its flag, exit 2, before any work."""

from __future__ import annotations

import subprocess
from typing import Any

import pytest

from meshimp.bench import hil
from meshimp.cli import args as args_
from tests.test_s19_cli_fuzz import _refused

# the last --seconds whose children (the service's --duration, the reference arm's
# seconds) get a duration a run takes
HIL_MAX_S = args_.MAX_DURATION_S - hil.WARM_S


@pytest.mark.parametrize("seconds", [HIL_MAX_S + hil.WARM_S / 2, args_.MAX_DURATION_S])
def test_bench_hil_seconds_its_children_would_refuse_is_refused_by_its_flag(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, seconds: float
) -> None:
    """The bench adds its warm-up to --seconds for its children: a value within WARM_S
    of the duration's bound was taken, and the service refused its own --duration (the
    child's error, after the reference pair had run), the reference arm tried to hold a
    cycle count it could not. The bound shown is the one that applies, not 1e+09
    rounded from it."""
    started: list[Any] = []

    def no_child(argv: Any, *args: Any, **kwargs: Any) -> None:
        started.append(argv)
        raise AssertionError(f"a child was started: {argv}")

    monkeypatch.setattr(subprocess, "Popen", no_child)
    text = repr(seconds)
    _refused(capsys, ["bench", "hil", "--seconds", text], "--seconds", text, repr(HIL_MAX_S))
    assert started == []

"""One-line errors: a user error raised by lady's own checks stays one plain line; one raised inside a
library (more often a bug than a mistake) also names the lady line that called the library."""

from __future__ import annotations

import numpy as np
import pytest

from lady.synth.geometry import Polyline
from lady.utils.cli import report_error


def test_lady_own_error_is_one_plain_line(capsys):
    from lady.model import build_lady

    with pytest.raises(ValueError) as info:
        build_lady("huge")
    report_error(info.value)
    err = capsys.readouterr().err
    assert err.startswith("error: unknown model size 'huge'") and err.count("\n") == 1
    assert "raised in" not in err


def test_library_error_names_the_calling_lady_line(capsys, monkeypatch):
    line = Polyline(np.stack([np.linspace(0, 10, 21), np.zeros(21)], 1))
    monkeypatch.setattr(line, "points", line.points[:0])  # an empty polyline: numpy's argmin raises
    with pytest.raises(ValueError) as info:
        line.project(np.array([1.0, 1.0]))
    report_error(info.value)
    err = capsys.readouterr().err
    assert err.startswith("error: attempt to get argmin of an empty sequence (raised in numpy")
    assert "called from lady/synth/geometry.py:" in err and "LADY_DEBUG=1" in err

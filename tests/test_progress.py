"""Progress bars draw on a terminal only: in a log file they would leave carriage returns and escapes."""

import io

from omegaconf import OmegaConf

from lady.utils.config import CONF_DIR, register_resolvers
from lady.utils.progress import progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_bars_write_nothing_to_a_file_and_draw_on_a_terminal():
    log, tty = io.StringIO(), _Terminal()
    assert list(progress_bar(range(3), file=log, mininterval=0)) == [0, 1, 2]
    assert log.getvalue() == ""
    assert list(progress_bar(range(3), file=tty, mininterval=0, desc="x")) == [0, 1, 2]
    assert "3/3" in tty.getvalue()
    off = _Terminal()
    list(progress_bar(range(3), file=off, enabled=False))
    assert off.getvalue() == ""


def test_the_training_bar_is_off_when_stderr_is_not_a_terminal(monkeypatch):
    register_resolvers()
    cfg = OmegaConf.load(f"{CONF_DIR}/callbacks/progress_bar.yaml")
    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert OmegaConf.to_container(cfg, resolve=True)["progress_bar"]["refresh_rate"] == 0

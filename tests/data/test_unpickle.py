"""The restricted unpickler admits tensors, arrays and builtins, and refuses everything else unexecuted."""

from __future__ import annotations

import gzip
import io
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from lady.data.cache import read_builder
from lady.data.errors import UnsafePickleError
from lady.data.unpickle import restricted_loads


class _System:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Print:
    def __reduce__(self):
        return (print, ("owned",))


class _OpenForWrite:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


class _Eval:
    def __reduce__(self):
        return (eval, ("1 + 1",))


def test_os_system_pickle_is_refused_and_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "log" / "tok" / "transfuser_feature.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wb", compresslevel=1) as f:
        pickle.dump({"camera_feature": torch.zeros(2), "x": _System(marker)}, f)
    # the same pickle through plain pickle would create the marker; ours must refuse before calling
    with pytest.raises(UnsafePickleError) as e:
        read_builder(path, token="tok")
    assert not marker.exists()
    msg = str(e.value)
    assert str(path) in msg and "tok" in msg and ("posix.system" in msg or "os.system" in msg)


@pytest.mark.parametrize("payload", ["print", "open", "eval"])
def test_builtin_callables_are_refused(tmp_path: Path, payload: str, capsys) -> None:
    marker = tmp_path / "written"
    obj = {"print": _Print(), "open": _OpenForWrite(marker), "eval": _Eval()}[payload]
    # plain pickle would print / create the file / evaluate; the restricted one refuses first
    with pytest.raises(UnsafePickleError, match=rf"(builtins|io)\.{payload}"):
        restricted_loads(pickle.dumps({"x": obj}), source="evil.pkl")
    assert not marker.exists() and "owned" not in capsys.readouterr().out


def test_admits_tensors_arrays_and_containers() -> None:
    data = {
        "t": torch.arange(6, dtype=torch.int64).reshape(2, 3)[:, 1:],
        "b": torch.tensor([True, False]),
        "dt": torch.float16,
        "size": torch.Size([2, 3]),
        "np": np.arange(4, dtype=np.float64),
        "npobj": np.array(["a", "bb"], dtype=object),
        "scalar": np.float32(2.5),
        "nested": [(1, 2.0, "s", None, b"x"), {3, 4}, frozenset({5}), complex(1, 2)],
    }
    for protocol in (2, 4, 5):
        got = restricted_loads(pickle.dumps(data, protocol=protocol))
        assert torch.equal(got["t"], data["t"]) and torch.equal(got["b"], data["b"])
        assert got["dt"] is torch.float16 and got["size"] == torch.Size([2, 3])
        np.testing.assert_array_equal(got["np"], data["np"])
        assert list(got["npobj"]) == ["a", "bb"] and got["scalar"] == np.float32(2.5)
        assert got["nested"] == data["nested"]


def test_persistent_ids_are_refused() -> None:
    """A torch.save stream refers to storages by persistent id, which a NAVSIM cache never does."""

    class _Persisting(pickle.Pickler):
        def persistent_id(self, obj):
            return "storage-0" if isinstance(obj, str) and obj == "x" else None

    buf = io.BytesIO()
    _Persisting(buf).dump({"x": "x"})
    with pytest.raises(UnsafePickleError, match="persistent id"):
        restricted_loads(buf.getvalue())


class _EvilStorage:
    """Pickles as torch.storage._load_from_bytes(<bytes of a pickle that calls os.system>)."""

    def __init__(self, inner: bytes):
        self.inner = inner

    def __reduce__(self):
        return (torch.storage._load_from_bytes, (self.inner,))


def test_malicious_storage_bytes_are_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    inner = pickle.dumps(_System(marker), protocol=2)
    with pytest.raises(UnsafePickleError, match="system"):
        restricted_loads(pickle.dumps({"x": _EvilStorage(inner)}))
    assert not marker.exists()


def test_zip_format_storage_bytes_fall_back_to_weights_only_load() -> None:
    buf = io.BytesIO()
    torch.save(torch.arange(4.0).untyped_storage(), buf)  # zip format, not what pickle.dumps makes
    got = restricted_loads(pickle.dumps({"x": _EvilStorage(buf.getvalue())}))
    assert torch.equal(
        torch.empty(0, dtype=torch.uint8).set_(got["x"]).view(torch.float32), torch.arange(4.0)
    )

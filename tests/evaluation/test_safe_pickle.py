"""The restricted unpickler: every pickle protocol's data, and no code under any protocol."""

from __future__ import annotations

from typing import Any

import builtins
import collections
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from stabledrive.evaluation.safe_pickle import UnsafePickleError, load_restricted, loads_restricted

PROTOCOLS = (0, 2, 4, 5)


def _data() -> dict:
    """What an mmcv infos/results file holds: arrays (empty ones too), bytes, scalars, ..."""
    return {
        "empty_boxes": np.zeros((0, 7)),
        "empty_names": np.array([], dtype="<U3"),
        "empty_int": np.zeros((0,), dtype=np.int64),
        "boxes": np.arange(14, dtype=np.float32).reshape(2, 7),
        "names": np.array(["car", "bus"]),
        "flags": np.ones(3, dtype=bool),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "empty_bytes": b"",
        "bytes": b"\x00\xffabc",
        "bytearray": bytearray(b"xy"),
        "scalar_f32": np.float32(1.5),
        "scalar_i64": np.int64(-3),
        "scalar_bool": np.bool_(True),
        "dtype": np.dtype("float32"),
        "ordered": collections.OrderedDict([("b", 1), ("a", [2.0])]),
        "default": collections.defaultdict(list, {"k": [1, 2]}),
        "set": {1, 2}, "frozenset": frozenset({"x"}), "complex": 1 + 2j, "tuple": (1, None),
        "tensor": torch.arange(4, dtype=torch.float32).reshape(2, 2),
        "empty_tensor": torch.zeros(0, 2),
        "map_annos": {0: [np.zeros((5, 2))], 1: []},
    }


def _assert_same(got: Any, expected: Any) -> None:
    assert type(got) is type(expected), (type(got), type(expected))
    if isinstance(expected, dict):
        assert list(got) == list(expected)
        for key in expected:
            _assert_same(got[key], expected[key])
        if isinstance(expected, collections.defaultdict):
            assert got.default_factory is expected.default_factory
    elif isinstance(expected, (list, tuple)):
        assert len(got) == len(expected)
        for a, b in zip(got, expected):
            _assert_same(a, b)
    elif isinstance(expected, np.ndarray):
        assert got.dtype == expected.dtype and got.shape == expected.shape
        np.testing.assert_array_equal(got, expected)
    elif isinstance(expected, torch.Tensor):
        assert got.dtype == expected.dtype and torch.equal(got, expected)
    else:
        assert got == expected


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_pickle_dump_of_every_protocol_reads_back(tmp_path, protocol):
    path = tmp_path / "infos.pkl"
    with open(path, "wb") as f:
        pickle.dump(_data(), f, protocol=protocol)  # mmcv.dump is protocol 2
    _assert_same(load_restricted(path), _data())


@pytest.mark.parametrize("zipfile", [False, True], ids=["legacy", "zip"])
def test_torch_save_files_read_back(tmp_path, zipfile):
    data = {key: value for key, value in _data().items() if key != "default"}
    path = tmp_path / "results.pth"
    torch.save(data, path, _use_new_zipfile_serialization=zipfile)
    _assert_same(load_restricted(path), data)


class _Calls:
    """Pickles as ``function(*args)``: what a malicious file would hold."""

    def __init__(self, function, *args) -> None:
        self.function, self.args = function, args

    def __reduce__(self):
        return (self.function, self.args)


def _payloads(marker: Path) -> dict[str, object]:
    command = f"touch {marker}"
    return {
        "os.system": _Calls(os.system, command),
        "builtins.eval": _Calls(builtins.eval, f"__import__('os').system({command!r})"),
        "builtins.exec": _Calls(builtins.exec, f"open({str(marker)!r}, 'w')"),
        "subprocess.call": _Calls(subprocess.call, ["touch", str(marker)]),
        "subprocess.Popen": _Calls(subprocess.Popen, ["touch", str(marker)]),
        "builtins.getattr": _Calls(getattr, _Calls(__import__, "os"), "system"),
        "builtins.open": _Calls(open, str(marker), "w"),
        # An allowed constructor fed code: the factory of a defaultdict, bytes(huge size).
        "defaultdict(os.system)": _Calls(collections.defaultdict, os.system),
        "bytes(size)": _Calls(bytes, 10 ** 12),
    }


@pytest.mark.parametrize("protocol", PROTOCOLS)
@pytest.mark.parametrize("name", list(_payloads(Path("x"))))
def test_code_is_refused_under_every_protocol(tmp_path, protocol, name):
    marker = tmp_path / "ran"
    payload = _payloads(marker)[name]
    path = tmp_path / "results.pkl"
    with open(path, "wb") as f:
        pickle.dump([{"img_bbox": {"final_planning": payload}}], f, protocol=protocol)
    with pytest.raises(UnsafePickleError) as error:
        load_restricted(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)
    assert not marker.exists()


def test_code_in_a_torch_save_file_is_refused(tmp_path):
    marker = tmp_path / "ran"
    for zipfile in (False, True):
        path = tmp_path / f"evil_{zipfile}.pth"
        torch.save({"x": _Calls(os.system, f"touch {marker}")}, path,
                   _use_new_zipfile_serialization=zipfile)
        with pytest.raises(UnsafePickleError, match=r"global (posix|nt)\.system"):
            load_restricted(path)
    assert not marker.exists()


def test_pickle_bytes_read_back_and_code_in_them_is_refused(tmp_path):
    """``loads_restricted``: the same allowlist on a pickle's bytes (e.g. a gzip file's
    content, NAVSIM's feature cache); errors name the given source."""
    data = {"sample_timestamp_us": torch.tensor(5, dtype=torch.int64), "log": "a"}
    read = loads_restricted(pickle.dumps(data), "cache/x.gz")
    assert read["log"] == "a" and torch.equal(read["sample_timestamp_us"], torch.tensor(5))
    marker = tmp_path / "ran"
    for payload in _payloads(marker).values():
        with pytest.raises(UnsafePickleError, match="^cache/x.gz: "):
            loads_restricted(pickle.dumps({"x": payload}), "cache/x.gz")
    assert not marker.exists()
    with pytest.raises(UnsafePickleError, match="cache/x.gz: not a readable pickle"):
        loads_restricted(b"not a pickle", "cache/x.gz")

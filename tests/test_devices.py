"""``preditor3d.devices``: the --device text checked without torch, then against what torch sees."""

import subprocess
import sys

import pytest

from preditor3d.devices import check_device, require_device


@pytest.mark.parametrize("text, expected", [("cpu", "cpu"), (" CPU ", "cpu"), ("cuda", "cuda"), ("CUDA:0", "cuda:0"),
                                            ("cuda:3", "cuda:3"), ("cuda:01", "cuda:1"), ("mps", "mps"),
                                            ("\tMps\n", "mps")])
def test_allowed_devices_are_normalised(text, expected):
    assert check_device(text) == expected


@pytest.mark.parametrize("text", ["gpu", "cuda:", "cuda:-1", "cuda:x", "cuda0", "tpu", "", "cpu:0", "cuda:0:1", None, 0])
def test_other_devices_are_one_line_listing_the_allowed_ones(text):
    with pytest.raises(ValueError) as err:
        check_device(text)
    msg = str(err.value)
    assert "\n" not in msg and "cpu, cuda, cuda:N, mps" in msg and repr(text) in msg


def test_check_device_imports_nothing():
    code = ("import sys; from preditor3d.devices import check_device; check_device('cuda:1'); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_require_device_checks_what_torch_sees(monkeypatch):
    torch = pytest.importorskip("torch")
    assert require_device("CPU") == torch.device("cpu")
    assert require_device(torch.device("cpu")) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError) as err:
        require_device("cuda")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("--device cuda: no CUDA GPU is visible to torch (") \
        and msg.endswith("; use --device cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert require_device("cuda:1") == torch.device("cuda:1")
    assert require_device("cuda") == torch.device("cuda")
    with pytest.raises(ValueError, match=r"^--device cuda:2: torch sees 2 CUDA GPUs \(cuda:0 to cuda:1\); use one"):
        require_device("cuda:2")
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"^--device cuda:1: torch sees 1 CUDA GPU \(cuda:0\)"):
        require_device("cuda:1")
    with pytest.raises(ValueError, match="must be one of"):
        require_device("gpu")


def test_require_device_refuses_mps_where_torch_has_none(monkeypatch):
    torch = pytest.importorskip("torch")
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"^--device mps: Apple's MPS backend is not available .*; use --device cpu$"):
        require_device("mps")

"""Process-wide malloc tuning for CPU inference."""

import pytest

import wmvae.runtime as runtime

pytestmark = pytest.mark.unit


def test_opt_out_by_environment(monkeypatch):
    monkeypatch.setattr(runtime, "_state", {})
    monkeypatch.setenv("WMVAE_MALLOC_TUNING", "0")
    called = []
    monkeypatch.setattr(runtime, "_mallopt_glibc", lambda: called.append(1) or True)
    assert runtime.retain_freed_memory() is False
    assert not called


def test_applies_once(monkeypatch):
    monkeypatch.setattr(runtime, "_state", {})
    monkeypatch.delenv("WMVAE_MALLOC_TUNING", raising=False)
    monkeypatch.setattr(runtime.sys, "platform", "linux")
    called = []
    monkeypatch.setattr(runtime, "_mallopt_glibc", lambda: called.append(1) or True)
    assert runtime.retain_freed_memory() is True
    assert runtime.retain_freed_memory() is True
    assert called == [1]


def test_non_linux_is_a_no_op(monkeypatch):
    monkeypatch.setattr(runtime, "_state", {})
    monkeypatch.delenv("WMVAE_MALLOC_TUNING", raising=False)
    monkeypatch.setattr(runtime.sys, "platform", "darwin")
    assert runtime.retain_freed_memory() is False


@pytest.mark.skipif(not runtime.sys.platform.startswith("linux"), reason="glibc only")
def test_glibc_accepts_the_settings():
    # On glibc, mallopt returns 1 for accepted values; other C libraries have no mallopt.
    import ctypes.util

    if "musl" in (ctypes.util.find_library("c") or ""):
        pytest.skip("musl libc")
    assert runtime._mallopt_glibc() is True

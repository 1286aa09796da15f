from pathlib import Path

import pytest

from smarttrack.pipelines.cache import cache_subdir, default_cache_dir


def test_cache_dir_follows_xdg_and_never_the_working_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("SMARTTRACK_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "smarttrack"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/dir")  # the spec says: ignore a relative XDG path
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "smarttrack"
    monkeypatch.setenv("SMARTTRACK_CACHE_DIR", str(tmp_path / "explicit"))
    assert default_cache_dir() == tmp_path / "explicit"
    assert default_cache_dir().is_absolute()


def test_cache_subdir_names_its_kinds(tmp_path):
    assert cache_subdir(tmp_path, "dcf") == tmp_path / "dcf"
    assert cache_subdir(str(tmp_path), "templates") == Path(tmp_path) / "templates"
    with pytest.raises(ValueError, match="unknown cache kind"):
        cache_subdir(tmp_path, "plans")

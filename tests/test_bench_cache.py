"""benchmarks.cache: cached inputs are keyed on the settings that made them (fast; no anny)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import cache


class Builder:
    """A build callable that counts its calls and writes one file (or raises halfway)."""

    def __init__(self, fail: bool = False):
        self.calls = 0
        self.fail = fail

    def __call__(self, folder: Path) -> None:
        self.calls += 1
        assert folder.is_dir() and not any(folder.iterdir())
        (folder / "payload.txt").write_text(f"build {self.calls}")
        if self.fail:
            raise RuntimeError("interrupted")


def entries(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir()) if root.exists() else []


def test_same_settings_reuse_the_folder(tmp_path, capsys):
    build = Builder()
    a = cache.cached("data", {"poses": 4, "bodies": 2, "seed": 0}, build, tmp_path)
    capsys.readouterr()
    b = cache.cached("data", {"seed": 0, "bodies": 2, "poses": 4}, build, tmp_path)   # key order is irrelevant
    assert a == b and build.calls == 1
    assert a.parent == tmp_path and a.name.startswith("data-")
    assert (a / "payload.txt").read_text() == "build 1"
    key = json.loads((a / cache.KEY_FILE).read_text())
    assert key["kind"] == "data" and key["settings"] == {"poses": 4, "bodies": 2, "seed": 0}
    assert "scape_core" in key["versions"]
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and str(a) in out and '"poses": 4' in out
    assert entries(tmp_path) == [a.name]                          # no temporary siblings left


def test_other_settings_or_versions_build_another_folder(tmp_path):
    build = Builder()
    a = cache.cached("data", {"poses": 4}, build, tmp_path)
    b = cache.cached("data", {"poses": 5}, build, tmp_path)
    c = cache.cached("model", {"poses": 4}, build, tmp_path)
    d = cache.cached("data", {"poses": 4}, build, tmp_path, versions={"anny": "0.0.1"})
    e = cache.cached("data", {"poses": 4}, build, tmp_path, versions={"anny": "0.0.2"})
    assert len({a, b, c, d, e}) == 5 and build.calls == 5
    assert cache.cached("data", {"poses": 4}, build, tmp_path, versions={"anny": "0.0.1"}) == d
    assert build.calls == 5


def test_package_version_is_part_of_the_key(tmp_path, monkeypatch):
    build = Builder()
    a = cache.cached("template", {"vertices": 100}, build, tmp_path)
    monkeypatch.setattr(cache, "package_versions", lambda: {"scape_core": "999"})
    b = cache.cached("template", {"vertices": 100}, build, tmp_path)
    assert a != b and build.calls == 2


@pytest.mark.parametrize("damage", ["missing", "different", "garbage"])
def test_folder_without_matching_key_is_rebuilt(tmp_path, damage, capsys):
    build = Builder()
    a = cache.cached("data", {"poses": 4}, build, tmp_path)
    key_file = a / cache.KEY_FILE
    if damage == "missing":
        key_file.unlink()
    elif damage == "different":
        key = json.loads(key_file.read_text())
        key["settings"]["poses"] = 5
        key_file.write_text(json.dumps(key))
    else:
        key_file.write_text("{not json")
    (a / "stale.txt").write_text("left by someone else")
    capsys.readouterr()
    b = cache.cached("data", {"poses": 4}, build, tmp_path)
    assert b == a and build.calls == 2
    assert "reusing" not in capsys.readouterr().out
    assert (b / "payload.txt").read_text() == "build 2" and not (b / "stale.txt").exists()
    assert cache.holds(b, cache.make_key("data", {"poses": 4}))
    assert entries(tmp_path) == [a.name]


def test_interrupted_build_leaves_nothing_reusable(tmp_path):
    with pytest.raises(RuntimeError, match="interrupted"):
        cache.cached("data", {"poses": 4}, Builder(fail=True), tmp_path)
    assert entries(tmp_path) == []                                 # the temporary sibling is gone too
    build = Builder()
    a = cache.cached("data", {"poses": 4}, build, tmp_path)
    assert build.calls == 1 and (a / "payload.txt").read_text() == "build 1"


def test_killed_build_is_never_reused(tmp_path):
    """A build killed outright leaves its temporary sibling (or, written by hand, a folder under the
    entry's name) without cache_key.json: neither is reused."""
    key = cache.make_key("data", {"poses": 4})
    target = cache.folder_for(key, tmp_path)
    (tmp_path / f".{target.name}.part-abc").mkdir(parents=True)
    target.mkdir()
    (target / "payload.txt").write_text("half")
    build = Builder()
    assert cache.cached("data", {"poses": 4}, build, tmp_path) == target
    assert build.calls == 1 and (target / "payload.txt").read_text() == "build 1"


def test_fresh_builds_a_temporary_folder_and_leaves_the_cache_alone(tmp_path):
    build = Builder()
    a = cache.cached("data", {"poses": 4}, build, tmp_path)
    f1 = cache.cached("data", {"poses": 4}, build, tmp_path, fresh=True)
    f2 = cache.cached("data", {"poses": 4}, build, tmp_path, fresh=True)
    assert build.calls == 3 and len({a, f1, f2}) == 3
    assert f1.parent != tmp_path and (f1 / "payload.txt").read_text() == "build 2"
    assert cache.key_of(f1) == cache.key_of(a)
    assert entries(tmp_path) == [a.name]
    cache._remove(f1), cache._remove(f2)


def test_root_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.ENV, str(tmp_path / "env_root"))
    assert cache.default_root() == tmp_path / "env_root"
    a = cache.cached("model", {"components": 3}, Builder())
    assert a.parent == tmp_path / "env_root"
    monkeypatch.delenv(cache.ENV)
    assert cache.default_root() == cache.DEFAULT_ROOT


def test_key_must_be_plain_data(tmp_path):
    with pytest.raises(TypeError):
        cache.cached("data", {"path": Path("x")}, Builder(), tmp_path)
    with pytest.raises(ValueError):
        cache.cached("data", {"tissue": float("nan")}, Builder(), tmp_path)
    with pytest.raises(ValueError):
        cache.cached("../data", {}, Builder(), tmp_path)
    assert cache.key_of(tmp_path) is None

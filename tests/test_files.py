"""qgf_core.files: atomic publishing with ordinary permissions, leftover temp files, the versioned-JSON reader."""

from __future__ import annotations

import json
import os
import time

import pytest

from qgf_core.errors import QGFError, SchemaMismatch
from qgf_core.files import atomic_write, read_versioned_json, remove_stale_temps, write_json_atomic


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def test_atomic_write_publishes_with_ordinary_permissions_or_leaves_the_target_alone(tmp_path):
    target = tmp_path / "sub" / "x.json"
    write_json_atomic(target, {"a": 1})
    assert json.loads(target.read_text()) == {"a": 1}
    assert os.stat(target).st_mode & 0o777 == 0o666 & ~_umask()
    with pytest.raises(RuntimeError), atomic_write(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in target.parent.iterdir()) == ["x.json"]


def test_leftover_temps_are_removed_only_when_old_and_unused(tmp_path):
    target = tmp_path / "labels.json"
    old, young, busy = (tmp_path / f".labels.json.{tag}.tmp" for tag in ("old", "young", "busy"))
    for p in (old, young, busy):
        p.write_text("")
    for p in (old, busy):
        os.utime(p, (time.time() - 600, time.time() - 600))
    assert remove_stale_temps(target, in_use=lambda p: p == busy) == [old]
    assert not old.exists() and young.exists() and busy.exists()
    os.utime(young, (time.time() - 600, time.time() - 600))
    write_json_atomic(target, {})  # every successful write cleans up after killed ones
    assert not young.exists() and not busy.exists()


@pytest.mark.parametrize(
    "content, error, message",
    [
        (None, QGFError, r"x\.json does not exist; re-run it\."),
        ("{not json", QGFError, r"x\.json is not valid JSON \(.* at line 1\); re-run it\."),
        ("[1, 2]", SchemaMismatch, r"x\.json does not hold a JSON object"),
        ('{"format": "qgf-labels", "version": 1}', SchemaMismatch, r"x\.json is not a qgf-thing file \(its format is 'qgf-labels'\)"),
        ('{"format": "qgf-thing", "version": 3}', SchemaMismatch, r"x\.json is qgf-thing version 3, newer than the version 2 this qgf reads; upgrade qgf\."),
        ('{"format": "qgf-thing", "version": 1}', SchemaMismatch, r"x\.json is qgf-thing version 1 but this qgf reads version 2; re-run it\."),
        ('{"format": "qgf-thing"}', SchemaMismatch, r"version None"),
    ],
)
def test_versioned_json_errors_are_one_sentence_naming_the_file(tmp_path, content, error, message):
    path = tmp_path / "x.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(error, match=message) as info:
        read_versioned_json(path, "qgf-thing", 2, fix="re-run it")
    assert "\n" not in str(info.value)


def test_versioned_json_reads_the_current_version(tmp_path):
    path = tmp_path / "x.json"
    write_json_atomic(path, {"format": "qgf-thing", "version": 2, "k": [1]})
    assert read_versioned_json(path, "qgf-thing", 2, fix="re-run it")["k"] == [1]


def test_file_sha256_reads_in_blocks_and_is_the_fingerprint_of_policies_and_critics(tmp_path):
    import hashlib

    from qgf_core.files import file_sha256, write_text_atomic
    from qgf_core.policy.loading import fingerprint

    path = tmp_path / "model.safetensors"
    data = bytes(range(256)) * 1000 + b"tail"
    path.write_bytes(data)
    assert file_sha256(path, block=1000) == file_sha256(path) == hashlib.sha256(data).hexdigest()
    assert fingerprint(path) == hashlib.sha256(data).hexdigest()[:16]
    write_text_atomic(tmp_path / "a.txt", "text\n")
    assert (tmp_path / "a.txt").read_text() == "text\n" and [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def _not_regular_targets(tmp_path):
    """(what, path) for each kind of target `publish` must never replace; a device node only where we may make one."""
    import stat

    targets = []
    device = tmp_path / "full"
    try:  # the same node as /dev/full (char 1, 7), made here so a failing test cannot replace the real one
        os.mknod(device, 0o666 | stat.S_IFCHR, os.makedev(1, 7))
        targets.append(("a character device", device))
    except (PermissionError, OSError):
        pass
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    targets.append(("a named pipe", fifo))
    (tmp_path / "folder").mkdir()
    targets.append(("a directory", tmp_path / "folder"))
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text('{"theirs": 1}')
    (tmp_path / "link.json").symlink_to(elsewhere)
    targets.append(("a symbolic link", tmp_path / "link.json"))
    (tmp_path / "dangling.json").symlink_to(tmp_path / "nowhere" / "x.json")
    targets.append(("a symbolic link", tmp_path / "dangling.json"))
    return targets


def test_publish_replaces_only_regular_files_and_refuses_devices_dirs_links_in_one_sentence(tmp_path):
    """Issue 29 item 1: `os.replace` onto /dev/full (as root) replaced the device node with our file."""
    import stat

    from qgf_core.files import publish, temp_beside, write_bytes_atomic

    for kind, target in _not_regular_targets(tmp_path):
        before = os.lstat(target)
        for write in (lambda: write_json_atomic(target, {"a": 1}), lambda: write_bytes_atomic(target, b"x")):
            with pytest.raises(QGFError, match=rf"^Refusing to write {target}: it is {kind}\b") as err:
                write()
            assert "\n" not in str(err.value) and str(err.value).endswith(".")
        after = os.lstat(target)
        assert (stat.S_IFMT(after.st_mode), after.st_ino) == (stat.S_IFMT(before.st_mode), before.st_ino), kind
    assert (tmp_path / "elsewhere.json").read_text() == '{"theirs": 1}'
    assert not list(tmp_path.glob(".*.tmp"))  # refused before any temp file was made

    # A target that changed between the temp file and the rename is refused too, and the temp removed.
    target = tmp_path / "later.json"
    tmp = temp_beside(target)
    target.mkdir()
    with pytest.raises(QGFError, match="it is a directory"):
        publish(tmp, target)
    assert not tmp.exists() and target.is_dir()

    regular = tmp_path / "ours.json"
    regular.write_text("{}")
    write_json_atomic(regular, {"b": 2})  # a regular file is still replaced
    assert json.loads(regular.read_text()) == {"b": 2}


def test_a_folder_that_cannot_be_written_is_one_sentence(tmp_path):
    from qgf_core.files import write_json_atomic

    (tmp_path / "afile").write_text("")
    with pytest.raises(QGFError, match=r"^Cannot create a file in .*afile to write x\.json \(.*\); make that folder writable or pick another path\.$") as err:
        write_json_atomic(tmp_path / "afile" / "x.json", {})
    assert "\n" not in str(err.value)

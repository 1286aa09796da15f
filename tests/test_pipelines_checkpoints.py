"""The checkpoint writer: the newest snapshot of each file reaches the disk, failures are kept for the stage."""

import json

from smarttrack.pipelines.checkpoints import CheckpointWriter, checkpoint_path


def test_the_newest_snapshot_is_written_and_a_reader_can_wait_for_it(tmp_path):
    writer = CheckpointWriter()
    path = checkpoint_path(tmp_path / "state", "uid-1")
    for i in range(50):
        writer.submit(path, {"frame": i})
    assert writer.flush(path)
    assert json.loads(path.read_text()) == {"frame": 49}
    assert writer.n_written + writer.n_superseded == 50 and writer.n_written >= 1
    assert writer.take_error(path) is None
    assert not list(path.parent.glob(".*.tmp"))  # the temporary file was renamed over the checkpoint


def test_a_failed_write_is_kept_for_the_submitter_once(tmp_path):
    writer = CheckpointWriter()
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the state directory should be")
    path = checkpoint_path(blocker, "uid-2")
    writer.submit(path, {"frame": 0})
    assert writer.flush()
    assert isinstance(writer.take_error(path), OSError)
    assert writer.take_error(path) is None

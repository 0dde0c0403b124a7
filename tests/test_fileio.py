import pytest

from roboflow4d.fileio import atomic_path


def test_atomic_path_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed mid-write")
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_keeps_the_old_file_until_the_new_one_is_complete(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"new")
        raise RuntimeError
    assert target.read_bytes() == b"old"
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"


def test_two_writers_of_one_file_never_share_a_temporary_file(tmp_path):
    target = tmp_path / "flows.h5"
    with atomic_path(target) as first, atomic_path(target) as second:
        assert first != second
        first.write_text("first, whole")
        second.write_text("second, whole")
    assert target.read_text() == "first, whole"  # the last to finish wins; neither is mixed or lost
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flows.h5"]


def test_a_record_is_replaced_only_by_a_result_on_the_same_inputs(tmp_path):
    import json

    import pytest

    from roboflow4d.errors import RoboFlow4DError
    from roboflow4d.fileio import refuse_other_inputs, write_json

    out = tmp_path / "eval.json"
    inputs = {"model": "runs/a/model", "flows": "data/f.h5", "split": "val"}
    refuse_other_inputs(out, inputs)  # nothing there yet
    write_json(out, {"horizon_l2": 0.02, "inputs": inputs})
    refuse_other_inputs(out, dict(inputs))  # a re-run on the same inputs may replace its own
    with pytest.raises(RoboFlow4DError, match=r"holds a result of other inputs \(flows 'data/f.h5'\); give another"):
        refuse_other_inputs(out, {**inputs, "flows": "data/other.h5"})
    legacy = tmp_path / "old.json"  # a record from before records had inputs: its model and flows fields
    legacy.write_text(json.dumps({"horizon_l2": 0.02, "model": "runs/a/model", "flows": "data/f.h5"}))
    refuse_other_inputs(legacy, inputs, legacy=("model", "flows"))
    with pytest.raises(RoboFlow4DError, match="other inputs"):
        refuse_other_inputs(legacy, {**inputs, "model": "runs/b/model"}, legacy=("model", "flows"))
    cut = tmp_path / "cut.json"
    cut.write_text('{"horizon_l2": 0.0')
    with pytest.raises(RoboFlow4DError, match="exists and is not a results file"):
        refuse_other_inputs(cut, inputs)
    with pytest.raises(RoboFlow4DError, match="is a folder; give a file name"):
        refuse_other_inputs(tmp_path, inputs)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(RoboFlow4DError, match="lies under .*a-file, which is a file"):  # before any work, not after it
        refuse_other_inputs(blocker / "eval.json", inputs)
    assert json.loads(out.read_text())["inputs"] == inputs  # nothing refused was touched


def test_inputs_recorded_since_a_later_version_are_compared_where_a_record_has_them(tmp_path):
    import pytest

    from roboflow4d.errors import RoboFlow4DError
    from roboflow4d.fileio import refuse_other_inputs, write_json

    inputs = {"model": "runs/a/model", "flows": "data/f.h5"}
    older = tmp_path / "older.json"  # written before records named the weights
    write_json(older, {"horizon_l2": 0.02, "inputs": inputs})
    refuse_other_inputs(older, {**inputs, "weights": "aaaa"}, added=("weights",))
    newer = tmp_path / "newer.json"
    write_json(newer, {"horizon_l2": 0.02, "inputs": {**inputs, "weights": "aaaa"}})
    refuse_other_inputs(newer, {**inputs, "weights": "aaaa"}, added=("weights",))
    with pytest.raises(RoboFlow4DError, match="other inputs \\(weights 'aaaa'\\)"):  # retrained at the same path
        refuse_other_inputs(newer, {**inputs, "weights": "bbbb"}, added=("weights",))


def test_file_digest_names_the_bytes(tmp_path):
    from roboflow4d.fileio import file_digest

    (tmp_path / "a").write_bytes(b"weights")
    (tmp_path / "b").write_bytes(b"weights!")
    assert file_digest(tmp_path / "a") == "9a129038d9a00aed"  # sha256(b"weights"), first 16 hex digits
    assert len(file_digest(tmp_path / "a")) == 16 and file_digest(tmp_path / "a") != file_digest(tmp_path / "b")

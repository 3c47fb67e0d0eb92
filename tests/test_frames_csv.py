"""frames.csv: the reader returns typed rows of what the writer wrote, reads older files, and
names the file and line of a cell it cannot read."""

import dataclasses

import pytest

from endomd_batch.errors import InputError
from endomd_batch.export.frames_csv import FrameRow, read_frames_csv, write_frames_csv
from endomd_batch.slam.frame_log import FrameLog, FramePath


def _logs(lens: bool) -> list[FrameLog]:
    first = FrameLog(frame=4, position=0, gate=True, rho=1.0, n_valid=5073, relocalized=False,
                     keyframe=True, track_ms=0.4, map_ms=83.94, n_static=1269,
                     path=FramePath.INIT, mapped=True, transient_fraction=0.0,
                     lens_fraction=0.03125 if lens else None, map_added=1269, map_pruned=0,
                     map_recycled=0, map_loss=2.300941)
    # gate closed, nothing fitted: no transient field render, no mapping statistics, NaN loss
    lost = FrameLog(frame=7, position=1, gate=False, rho=0.0412, n_valid=31, relocalized=True,
                    keyframe=False, track_ms=19.06, map_ms=0.0, n_static=1269,
                    path=FramePath.LOST, mapped=False, map_loss=float("nan"))
    return [first, lost]


def test_rows_read_back_typed_and_write_the_same_bytes(tmp_path):
    for lens in (False, True):
        path = tmp_path / f"frames_{lens}.csv"
        write_frames_csv(path, _logs(lens))
        first, lost = read_frames_csv(path)
        assert first == FrameRow(frame=4, gate=True, rho=1.0, n_valid=5073, relocalized=False,
                                 keyframe=True, track_ms=0.4, map_ms=83.9, n_static=1269,
                                 path="init", mapped=True, transient_fraction=0.0,
                                 lens_fraction=0.0312 if lens else None, map_added=1269,
                                 map_pruned=0, map_recycled=0, map_loss=2.30094)
        assert lost == FrameRow(frame=7, gate=False, rho=0.0412, n_valid=31, relocalized=True,
                                keyframe=False, track_ms=19.1, map_ms=0.0, n_static=1269,
                                path="lost", mapped=False)
        again = tmp_path / "again.csv"
        write_frames_csv(again, [first, lost])
        assert again.read_bytes() == path.read_bytes()
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.gate = False


def test_a_file_of_the_first_version_reads_with_the_later_columns_empty(tmp_path):
    # the slam stage's first frames.csv: no transient_fraction, lens_fraction or map_* columns
    path = tmp_path / "frames.csv"
    path.write_text("frame,gate,rho,n_valid,relocalized,keyframe,track_ms,map_ms,n_static,path,"
                    "mapped\n0,1,1.0000,900,0,1,0.3,50.2,400,init,1\n"
                    "1,0,0.0500,12,0,0,8.1,0.0,400,lost,0\n")
    rows = read_frames_csv(path)
    assert [(r.frame, r.gate, r.keyframe, r.mapped, r.path) for r in rows] == [
        (0, True, True, True, "init"), (1, False, False, False, "lost")]
    assert rows[1].rho == 0.05 and rows[0].n_static == 400
    assert all(r.transient_fraction is None and r.lens_fraction is None and r.map_added is None
               and r.map_loss is None for r in rows)


@pytest.mark.parametrize("column, cell, problem", [
    ("rho", "high", "line 3: column rho is 'high', not a number"),
    ("n_valid", "9.5", "line 3: column n_valid is '9.5', not a whole number"),
    ("gate", "yes", "line 3: column gate is 'yes', not 0 or 1"),
    ("frame", "", "line 3: no value in column frame"),
    ("map_loss", "-", "line 3: column map_loss is '-', not a number"),
])
def test_a_bad_cell_names_the_file_line_and_column(tmp_path, column, cell, problem):
    path = tmp_path / "frames.csv"
    write_frames_csv(path, _logs(lens=False))
    header, *lines = path.read_text().splitlines()
    at = header.split(",").index(column)
    cells = lines[1].split(",")
    cells[at] = cell
    path.write_text("\n".join([header, lines[0], ",".join(cells)]) + "\n")
    with pytest.raises(InputError) as err:
        read_frames_csv(path)
    assert str(err.value) == f"{path}: {problem}"


def test_a_file_without_a_required_column_names_it(tmp_path):
    path = tmp_path / "frames.csv"
    path.write_text("frame,rho,n_valid\n0,1.0,5\n")
    with pytest.raises(InputError, match=r"line 1: no column gate, relocalized, keyframe"):
        read_frames_csv(path)
    path.write_text("")
    with pytest.raises(InputError, match=r"frames\.csv: line 1: no column frame, gate"):
        read_frames_csv(path)


def test_a_row_has_the_fields_of_the_log_but_its_store_position():
    # the writer reads either by attribute: a field added to one and not the other would be lost
    log = [f.name for f in dataclasses.fields(FrameLog) if f.name != "position"]
    assert [f.name for f in dataclasses.fields(FrameRow)] == log

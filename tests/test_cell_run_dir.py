"""Run directories (cell/records.py new_run_dir): unique even when several processes or threads
start a run in the same second in one runs folder (bench_deploy runs scenes in parallel)."""
import threading

from cell import records


def test_runs_started_in_the_same_second_get_a_directory_each(tmp_path, monkeypatch):
    monkeypatch.setattr(records.time, "strftime", lambda fmt: "20261221-052415")
    barrier = threading.Barrier(12)
    made, errors = [], []

    def start_a_run():
        barrier.wait()
        try:
            made.append(records.new_run_dir(tmp_path / "runs", "sim"))
        except OSError as err:                       # what the exists-then-mkdir race raised
            errors.append(err)

    threads = [threading.Thread(target=start_a_run) for _ in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(made)) == 12
    assert all((p / "captures").is_dir() for p in made)
    assert sorted(p.name for p in made)[:2] == ["sim-20261221-052415", "sim-20261221-052415-1"]


def test_an_existing_directory_is_never_reused(tmp_path, monkeypatch):
    monkeypatch.setattr(records.time, "strftime", lambda fmt: "20261221-052415")
    (tmp_path / "sim-20261221-052415").mkdir()
    (tmp_path / "sim-20261221-052415" / "cycles.jsonl").write_text("{}\n")
    path = records.new_run_dir(tmp_path, "sim")
    assert path.name == "sim-20261221-052415-1" and (tmp_path / "sim-20261221-052415" / "cycles.jsonl").read_text() == "{}\n"

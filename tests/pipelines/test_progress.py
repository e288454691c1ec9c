"""Progress: one line per step in a log, nothing when quiet."""
from pipelines.progress import steps


def test_progress_in_a_log_is_a_line_per_step_not_per_task(capsys):
    with steps(5, "bar quasistatic, wave 1/3") as bar:      # stderr is captured: not a terminal
        for _ in range(5):
            bar.update(1)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("bar quasistatic, wave 1/3: 5/5 task(s) done")
    with steps(5, "quiet", progress=False) as bar:
        bar.update(5)
    assert capsys.readouterr().err == ""

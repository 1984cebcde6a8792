"""gaprt-sim CLI smoke runs: pictures are written, benchmarks print measured JSON, bad gap files fail clearly."""
import json

from sim_bridge.cli import main


def test_show_and_render_write_pngs(tmp_path, capsys):
    assert main(["show", "--gaps", "hard", "--out", str(tmp_path / "g.png")]) == 0
    assert (tmp_path / "g.png").stat().st_size > 20_000
    assert main(["render", "--gaps", "simple", "--seed", "2", "--distance", "1.0", "--out", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert "simple/" in capsys.readouterr().out


def test_bench_prints_measured_json(capsys):
    assert main(["bench", "--envs", "64", "--seconds", "0.3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n_envs"] == 64 and res["steps"] > 0 and res["env_steps_per_s"] > 0
    assert res["physics_substeps"] == 4
    assert main(["bench", "--render", "--envs", "4", "--seconds", "0.3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames_per_s"] > 0


def test_bad_gap_file_is_refused_with_its_name(tmp_path, capsys):
    bad = tmp_path / "mine.toml"
    bad.write_text('[[gap]]\nname = "sliver"\nvertices_cm = [[0, 0], [10, 0], [20, 0]]\n')
    assert main(["show", "--gaps", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "mine.toml" in err and "gap #1 ('sliver')" in err and "zero area" in err

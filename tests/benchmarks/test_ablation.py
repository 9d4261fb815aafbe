"""The equal-budget timestep ablation command: pair selection as the results page, one row per setting."""

from __future__ import annotations

from benchmarks.ablation import SETTINGS, main, select_test_pairs
from diffpcr.model import save_checkpoint
from tests.helpers import make_pair_npz, tiny_config, tiny_model


def test_ablation_table_compares_two_checkpoints_on_filtered_test_pairs(tmp_path, capsys):
    data = tmp_path / "synthetic"
    for i in range(3):  # a near-rigid pair (amplitude 0) is dropped by the 4DMatch-F filter
        make_pair_npz(data / "test" / "shape" / f"cam1_000{i}_cam2_000{i + 1}.npz", n=300, seed=i,
                      amplitude=0.0 if i == 0 else 0.08)
    refs = select_test_pairs(data, 5)
    assert [r.name for r in refs] == ["shape/cam1_0001_cam2_0002.npz", "shape/cam1_0002_cam2_0003.npz"]
    assert len(select_test_pairs(data, 1)) == 1
    cfg = tiny_config(denoiser={"use_timestep": False})
    with_t = save_checkpoint(tmp_path / "a.pt", tiny_model())
    without_t = save_checkpoint(tmp_path / "b.pt", tiny_model(cfg))
    out = tmp_path / "table.md"
    assert main(["--with-t", str(with_t), "--without-t", str(without_t), "--data", str(data), "--pairs", "2",
                 "--out", str(out)]) == 0
    table = out.read_text()
    rows = [ln for ln in table.splitlines() if ln.startswith("| synthetic |")]
    assert len(rows) == len(SETTINGS) and all(ln.endswith("| 2 |") for ln in rows)
    assert table == capsys.readouterr().out
    assert main(["--with-t", str(tmp_path / "missing.pt"), "--without-t", str(without_t), "--data", str(data)]) == 2

from pathlib import Path

import pytest

from endomd_batch.config import config_to_yaml, load_config
from endomd_batch.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_paper_config_holds_the_papers_values():
    cfg = load_config(REPO / "configs" / "paper.yaml")
    assert (cfg.ingest.width_px, cfg.ingest.height_px) == (675, 540)
    assert cfg.mapping.iterations == 25
    assert cfg.decomposition.transient_per_frame == 1000
    assert cfg.memory.candidates == 10
    assert cfg.gate.min_match_fraction == 0.15 and cfg.gate.min_valid_pairs == 500
    assert cfg.tracking.transient_gamma == 2.0
    assert cfg.mapping.lambda_rgb == cfg.mapping.lambda_depth == 1.0
    assert cfg.decomposition.w_transient == cfg.decomposition.w_background == 0.01
    assert cfg.mapping.sh_degree == 0


def test_cpu_preset_extends_paper_and_lowers_cost():
    cpu = load_config(REPO / "configs" / "cpu.yaml")
    paper = load_config(REPO / "configs" / "paper.yaml")
    assert cpu.ingest.width_px < paper.ingest.width_px
    assert cpu.mapping.iterations < paper.mapping.iterations
    assert cpu.gate == paper.gate  # inherited unchanged


def test_set_overrides_win_and_parse_types():
    cfg = load_config(REPO / "configs" / "cpu.yaml", ["mapping.iterations=3", "memory.enabled=false"])
    assert cfg.mapping.iterations == 3
    assert cfg.memory.enabled is False


def test_unknown_key_is_rejected_naming_it(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mapping:\n  iteratons: 3\n")
    with pytest.raises(ConfigError, match=r"unknown key 'mapping\.iteratons'") as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_out_of_range_value_is_rejected_naming_it():
    with pytest.raises(ConfigError, match=r"gate\.min_match_fraction"):
        load_config(None, ["gate.min_match_fraction=1.5"])


def test_extends_chain_and_cycle(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\nseed: 3\n")
    (tmp_path / "b.yaml").write_text("mapping:\n  iterations: 7\n")
    cfg = load_config(tmp_path / "a.yaml")
    assert cfg.seed == 3 and cfg.mapping.iterations == 7
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(tmp_path / "a.yaml")


def test_malformed_yaml_names_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("mapping:\n  iterations: [1, 2\n")
    with pytest.raises(ConfigError, match="line"):
        load_config(p)


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config(REPO / "configs" / "cpu.yaml", ["seed=9"])
    p = tmp_path / "resolved.yaml"
    p.write_text(config_to_yaml(cfg))
    assert load_config(p) == cfg


def test_every_section_is_on_one_base_beside_its_component_and_reexported():
    import endomd_batch.config as config
    import endomd_batch.config.models as models
    from endomd_batch.config.models import DecompositionSettings, EndoMDConfig
    from endomd_batch.settings_base import Section

    home = {"ingest": "data", "matching": "matching", "tracking": "slam", "gate": "slam",
            "memory": "slam", "mapping": "slam", "decomposition": "slam", "checkpoint": "slam",
            "render": "splat", "field": "splat", "densify": "splat", "prune": "splat",
            "evaluation": "evaluate", "export": "export"}
    sections = {k: f.annotation for k, f in EndoMDConfig.model_fields.items() if k in home}
    assert sections.keys() == home.keys()
    nested = [DecompositionSettings.model_fields[k].annotation for k in ("lens_evidence", "field")]
    for key, cls in [*sections.items(), ("decomposition", nested[0]), ("field", nested[1])]:
        assert issubclass(cls, Section), key
        assert cls.__module__.split(".")[1] == home[key], (key, cls.__module__)
        assert getattr(models, cls.__name__) is cls  # still importable from config.models
        assert getattr(config, cls.__name__) is cls  # … and from config


def test_every_section_validates_assignments():
    cfg = load_config(None)
    for section, key, bad in [("render", "tile_size_px", 1), ("field", "lr_colors", -1.0),
                              ("prune", "min_opacity", 5.0), ("tracking", "huber_mm", 0.0),
                              ("export", "voxel_mm", 0.0), ("evaluation", "ssim_window_px", 1)]:
        with pytest.raises(ValueError, match=key):
            setattr(getattr(cfg, section), key, bad)

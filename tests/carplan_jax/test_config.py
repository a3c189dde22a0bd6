"""Config presets, JSON round trip, overrides and validation."""

from __future__ import annotations

import json

import pytest

from carplan_jax import config as C


@pytest.mark.parametrize("name", C.PRESETS)
def test_presets_load_and_round_trip(name):
    cfg = C.load_config(name)
    assert cfg.name == name
    again = C.from_json(C.to_json(cfg))
    assert again == cfg
    assert json.loads(C.to_json(cfg))["model"]["dim"] == cfg.model.dim


def test_paper_sizes():
    m = C.load_config("paper").model
    assert (m.dim, m.encoder_layers, m.decoder_layers) == (128, 4, 4)
    assert (m.num_experts, m.top_k, m.num_shared_experts) == (16, 2, 2)
    assert m.num_moe_layers == 3


def test_overrides():
    cfg = C.load_config(
        "tiny",
        [
            "model.num_experts=8",
            "model.top_k=all",
            "loss.w_disp=0.5",
            "model.use_sse=false",
        ],
    )
    assert cfg.model.num_experts == 8
    assert cfg.model.top_k == "all" and cfg.model.num_routed_active == 8
    assert cfg.loss.w_disp == 0.5 and isinstance(cfg.loss.w_disp, float)
    assert cfg.model.use_sse is False and cfg.model.num_moe_layers == 0
    assert C.override(cfg, ["model.router=mlp"]).model.router == "mlp"


@pytest.mark.parametrize(
    "item, match",
    [
        ("model.num_expert=8", "unknown config key"),
        ("nope.x=1", "unknown config key"),
        ("model=1", "section"),
        ("model.dim", "key=value"),
        ("model.router=foo", "router"),
        ("model.dpe_target=cars", "dpe_target"),
        ("model.top_k=99", "top_k"),
        ("model.use_dpe=3", "true/false"),
    ],
)
def test_bad_overrides_raise(item, match):
    with pytest.raises(ValueError, match=match):
        C.override(C.load_config("tiny"), [item])


def test_from_dict_unknown_key_raises():
    d = C.to_dict(C.load_config("tiny"))
    d["model"]["bogus"] = 1
    with pytest.raises(ValueError, match="bogus"):
        C.from_dict(d)


def test_load_json_file(tmp_path):
    cfg = C.load_config("cpu")
    path = tmp_path / "c.json"
    path.write_text(C.to_json(cfg))
    assert C.load_config(str(path), ["train.seed=3"]).train.seed == 3
    with pytest.raises(ValueError, match="neither a preset"):
        C.load_config(str(tmp_path / "missing.json"))

"""Typed configuration: training configs, model configs, rig files and service settings reject what they do not
know, naming the file (or variable) and the key, and the serve flags are generated from the settings."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from occupancy.config import CONFIG_DIR, ConfigError, ModelConfig, TrainingConfig, load_config
from occupancy.sim.family import DEFAULT_FAMILY, load_family
from occupancy.sim.objects import FINE_OCCUPANCY_CACHE_ENV
from occupancy.sim.rig import DEFAULT_RIG, load_rig
from occupancy.sim.schema import RigError
from occupancy_cli.main import build_parser, main
from occupancy_service.settings import OTHER_VARIABLES, Settings, SettingsError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MANIFEST = ROOT / "occupancy" / "models" / "default" / "manifest.json"


def _config_file(tmp_path: Path, data: dict, name: str = "bad.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def _error(path_or_name) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        load_config(path_or_name)
    return e.value


def test_shipped_configs_load_complete_and_inherit_from_their_base():
    shipped = sorted(p.stem for p in CONFIG_DIR.glob("*.json"))
    assert shipped == ["base", "cpu", "paper", "rigs", "tiny"]
    configs = {name: load_config(name) for name in shipped}
    assert all(isinstance(c, TrainingConfig) for c in configs.values())
    cpu, rigs = configs["cpu"], configs["rigs"]
    assert (cpu.model.point_colours, cpu.train.seed, cpu.train.steps) == (True, 1, 8000)
    # rigs names cpu as its base: cpu's model but for the shipped model's encoder, cpu's seed, its own schedule and
    # source views
    assert rigs.model.updated({"encoder_channels": None, "encoder_strides": None}) == cpu.model
    assert rigs.model.encoder_channels is not None and rigs.train.seed == 1
    assert (rigs.train.steps, rigs.train.max_source_views, rigs.train.source_pool) == (2000, 8, "any")
    assert rigs.train.depth_weight == configs["base"].train.depth_weight
    assert configs["paper"].train.depth_weight == 0.0
    assert rigs.description != cpu.description and rigs.description.startswith("Any-rig")  # not inherited
    assert load_config(CONFIG_DIR / "tiny.json") == configs["tiny"]  # by path as by name


def test_a_misspelt_key_names_the_file_and_the_key(tmp_path):
    bad = _config_file(tmp_path, {"base": str(CONFIG_DIR / "tiny.json"), "train": {"stpes": 5}})
    e = _error(bad)
    assert (e.path, e.key) == (str(bad), "train.stpes")
    assert e.problem.startswith("unknown key; did you mean 'steps'?"), e.problem
    assert str(e).startswith(f"{bad}: train.stpes: unknown key"), e
    e = _error(_config_file(tmp_path, {"base": str(CONFIG_DIR / "tiny.json"), "modle": {}}))
    assert e.key == "modle" and "did you mean 'model'?" in e.problem
    # comments are the fields' descriptions now: a _doc key is an unknown key like any other
    e = _error(_config_file(tmp_path, {"base": str(CONFIG_DIR / "tiny.json"), "_doc": "a note"}))
    assert e.key == "_doc" and e.problem.startswith("unknown key")


@pytest.mark.parametrize(
    ("train", "key", "problem"),
    [
        ({"steps": "5"}, "train.steps", "wrong type"),
        ({"steps": 5.5}, "train.steps", "wrong type"),
        ({"rays_per_step": True}, "train.rays_per_step", "wrong type"),
        ({"lr": -1e-4}, "train.lr", "out of range"),
        ({"changed_ray_fraction": 1.5}, "train.changed_ray_fraction", "out of range"),
        ({"depth_labels": "lidar"}, "train.depth_labels", "wrong type or value"),
        ({"precision": "fp16"}, "train.precision", "wrong type or value"),
        ({"eval_setting_shares": {"both_eyes": 0.1}}, "train.eval_setting_shares", "unknown evaluation settings"),
        ({"max_source_views": 9}, "train", "max_source_views 9 exceeds model.max_views 8"),
    ],
)
def test_wrong_types_and_values_name_the_file_and_the_key(tmp_path, train, key, problem):
    bad = _config_file(tmp_path, {"base": str(CONFIG_DIR / "tiny.json"), "train": train})
    e = _error(bad)
    assert (e.path, e.key) == (str(bad), key) and e.problem.startswith(problem), e


def test_a_base_chain_names_the_file_that_holds_the_problem(tmp_path):
    base = _config_file(tmp_path, {"base": str(CONFIG_DIR / "tiny.json"), "model": {"mlp_widht": 32}}, "base.json")
    child = _config_file(tmp_path, {"base": "base.json", "train": {"steps": 3}}, "child.json")
    e = _error(child)
    assert (e.path, e.key) == (str(base), "model.mlp_widht")
    e = _error(_config_file(tmp_path, {"name": "alone", "version": "1"}, "alone.json"))  # no base: must be complete
    assert e.path.endswith("alone.json") and e.problems == [(k, "missing key") for k in ("workspace", "model", "train")]
    e = _error(_config_file(tmp_path, {"base": "missing.json"}, "orphan.json"))
    assert e.path == str(tmp_path / "orphan.json") and e.key == "base"
    assert "'missing.json' is neither a file next to this config nor a shipped config" in e.problem
    _config_file(tmp_path, {"base": "loop_b.json"}, "loop_a.json")
    _config_file(tmp_path, {"base": "loop_a.json"}, "loop_b.json")
    e = _error(tmp_path / "loop_a.json")
    assert e.key == "base" and "comes back to" in e.problem
    e = _error("no_such_config")
    assert e.key == "(file)" and "not a shipped config (base, cpu, paper, rigs, tiny)" in e.problem


def test_a_config_of_ones_own_extends_a_shipped_config_by_name(tmp_path):
    mine = load_config(_config_file(tmp_path, {"base": "cpu", "train": {"steps": 7}}, "mine.json"))
    cpu = load_config("cpu")
    assert mine.train.steps == 7 and mine.model == cpu.model and mine.workspace == cpu.workspace


def test_configs_are_frozen_and_updates_are_validated_again():
    tiny = load_config("tiny")
    with pytest.raises(ValidationError, match="frozen"):
        tiny.train.steps = 3
    assert tiny.updated({"train": {"steps": 3}}).train.steps == 3 and tiny.train.steps == 200
    with pytest.raises(ConfigError, match=re.escape("command line: train.steps: out of range")):
        tiny.updated({"train": {"steps": -1}}, "command line")
    assert tiny.updated({"train": {"eval_setting_shares": {"left_lmr": 0.5}}}).train.eval_setting_shares == {
        "left_mid": 0.15,
        "stereo_mid": 0.15,
        "left_lmr": 0.5,
    }  # an object merges with the one it updates, as a file's with its base's


def test_train_options_go_through_the_config_validation(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "--config", "tiny", "--data", str(tmp_path / "no_data"), "--out", str(run)]
    with pytest.raises(SystemExit) as e:
        main([*argv, "--steps", "-1"])
    assert str(e.value.code).startswith("occupancy: error: command line: train.steps: out of range"), e.value.code
    with pytest.raises(SystemExit) as e:
        main([*argv, "--train-scenes", "0"])
    assert "command line: train.train_scenes: out of range" in str(e.value.code)
    bad = _config_file(tmp_path, {"base": str(CONFIG_DIR / "tiny.json"), "train": {"stpes": 5}})
    with pytest.raises(SystemExit) as e:
        main(["train", "--config", str(bad), "--data", str(tmp_path / "no_data"), "--out", str(run)])
    assert str(e.value.code).startswith(f"occupancy: error: {bad}: train.stpes: unknown key"), e.value.code
    assert not run.exists()  # refused before anything was written


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["simulate", "--out", "{tmp}/sim", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (["simulate", "--out", "{tmp}/sim", "--scenes", "0"], "argument --scenes: must be >= 1, got 0"),
        (["simulate", "--out", "{tmp}/a_file", "--scenes", "1"], "a_file: --out: a file, not a dataset folder"),
        (["bench", "--runs", "0"], "argument --runs: must be >= 1, got 0"),
        (["eval", "--data", "{tmp}", "--include", "{tmp}/a_file"], "a_file: --include: not a readable results.json"),
        (["export", "--model", "{tmp}/a_file", "--out", "{tmp}/export"], "a_file: is not a model file"),
    ],
)
def test_bad_command_line_values_and_files_are_named_not_a_traceback(tmp_path, capsys, argv, message):
    (tmp_path / "a_file").write_text("{not json")
    with pytest.raises(SystemExit) as e:
        main([a.format(tmp=tmp_path) for a in argv])
    assert message in f"{e.value.code} {capsys.readouterr().err}"
    assert not (tmp_path / "sim").exists()


def test_the_shipped_models_config_loads_and_model_configs_reject_unknown_keys():
    manifest = json.loads(SHIPPED_MANIFEST.read_text())
    shipped = ModelConfig.from_dict(manifest["model_config"])
    assert shipped == ModelConfig.from_config(load_config("rigs"))  # the config that fine-tunes it (own_rig.md)
    assert ModelConfig.from_dict(shipped.to_dict()) == shipped
    # the cpu config's network but for the encoder: a full-resolution LightEncoder
    assert shipped.updated({"encoder_channels": None, "encoder_strides": None}) == ModelConfig.from_config(
        load_config("cpu")
    )
    assert shipped.encoder_channels == (16, 32, 32, 64, 64, 64) and shipped.encoder_strides == (1, 2, 1, 2, 1, 1)
    older = {k: v for k, v in manifest["model_config"].items() if not k.startswith("point_colour_")}
    assert ModelConfig.from_dict(older).point_colour_patch_px == 0.0  # files from before the option: its default
    with pytest.raises(ConfigError) as e:
        ModelConfig.from_dict({**manifest["model_config"], "mlp_widht": 64}, "m/manifest.json: model_config")
    assert str(e.value).startswith("m/manifest.json: model_config: mlp_widht: unknown key; did you mean 'mlp_width'?")
    with pytest.raises(ConfigError, match="bounds_max: must exceed bounds_min"):
        ModelConfig.from_dict({**manifest["model_config"], "bounds_max": [0.3, -0.5, 0.3]})


def test_a_misspelt_key_in_a_rig_file_names_the_file_and_the_key(tmp_path):
    rig = json.loads(DEFAULT_RIG.read_text())
    rig["head"]["tilt_degs"] = rig["head"].pop("tilt_deg")
    bad = _config_file(tmp_path, rig, "rig.json")
    with pytest.raises(RigError) as e:
        load_rig(bad)
    assert f"{bad}: head.tilt_degs: unknown key; did you mean 'tilt_deg'?" in str(e.value), e.value
    assert isinstance(e.value, ConfigError)  # one kind of error for every config file
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--rig", str(bad), "--out", str(tmp_path / "out"), "--scenes", "1"])
    assert f"{bad}: head.tilt_degs: unknown key" in str(e.value.code)
    assert not (tmp_path / "out").exists()
    family = json.loads(DEFAULT_FAMILY.read_text())
    family["objects"]["per_scenes"] = family["objects"].pop("per_scene")
    bad = _config_file(tmp_path, family, "family.json")
    with pytest.raises(RigError) as e:
        load_family(bad)
    assert f"{bad}: objects.per_scenes: unknown key; did you mean 'per_scene'?" in str(e.value), e.value


def test_a_rig_whose_workspace_holds_too_many_voxels_or_that_nests_too_deep_is_refused_naming_the_file(tmp_path):
    """A 50 m box at 1 mm had passed, to fail allocating 115 TiB after the first scene rendered."""
    rig = json.loads(DEFAULT_RIG.read_text())
    rig["workspace"] |= {"bounds_max": [50.0, 50.0, 50.0], "voxel_size": 0.001}
    bad = _config_file(tmp_path, rig, "rig.json")
    with pytest.raises(RigError, match=rf"{bad}: workspace: .*voxels of 0.001 m, over the limit"):
        load_rig(bad)
    rig = json.loads(DEFAULT_RIG.read_text())
    rig["workspace"]["bounds_max"][2] = 1e-9
    thin = _config_file(tmp_path, rig, "thin.json")
    with pytest.raises(RigError, match=rf"{thin}: workspace: every side of the box must hold a voxel"):
        load_rig(thin)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_rig(deep)


@pytest.mark.parametrize(
    ("change", "key", "problem"),
    [
        (lambda r: r["head"].update(pivot=[-0.9, 0.0, -5.0]), "head.pivot", "not above the table top"),
        (
            lambda r: r["static_cameras"]["cameras"][0].update(eye=[0.7, 0.2, -0.02]),
            "static_cameras.cameras[0].eye",
            "not above the table top",
        ),
        (
            lambda r: r["static_cameras"]["cameras"][0].update(target=[0.0, 0.0, 50.0]),
            "static_cameras.cameras[0]",
            "sees none of the workspace box",
        ),
        (lambda r: r["render"].update(near=0.99, far=1.0), "head_cameras.eye_left", "outside render near 0.99"),
    ],
)
def test_a_rig_whose_cameras_cannot_see_the_workspace_is_refused(tmp_path, change, key, problem):
    """Such rigs had rendered white images, 0 depth or 99 % invalid pixels without a word."""
    rig = json.loads(DEFAULT_RIG.read_text())
    change(rig)
    bad = _config_file(tmp_path, rig, "rig.json")
    with pytest.raises(RigError, match=re.escape(f"{bad}: {key}: ") + ".*" + problem):
        load_rig(bad)


def test_a_family_whose_aspect_ratios_make_images_too_tall_is_refused_naming_its_key(tmp_path):
    family = json.loads(DEFAULT_FAMILY.read_text())
    family["head"]["eyes"]["aspect_ratios"] = ["1:99"]
    bad = _config_file(tmp_path, family, "family.json")
    with pytest.raises(RigError, match=re.escape(f"{bad}: head.eyes.aspect_ratios: '1:99' makes images up to")):
        load_family(bad)


def _serve_parser() -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["serve"]


def test_serve_has_a_flag_for_every_setting_but_the_key_typed_and_described_by_it():
    actions = {a.dest: a for a in _serve_parser()._actions if a.dest != "help"}
    assert set(actions) == set(Settings.model_fields) - {"api_key"}
    for name, action in actions.items():
        field = Settings.model_fields[name]
        assert f"--{name.replace('_', '-')}" in action.option_strings
        assert field.description in action.help and f"OCCUPANCY_{name.upper()}" in action.help, name
    assert actions["precision"].choices == ("auto", "bf16", "fp32") and actions["port"].type is int
    # the flags the serve command had before keep their names
    assert {"--model", "--request-timeout", "--no-warmup"} <= {o for a in actions.values() for o in a.option_strings}
    args = build_parser().parse_args(
        ["serve", "--model", "m", "--max-voxels", "5", "--request-timeout", "3", "--no-warmup", "--precision", "fp32"]
    )
    assert (args.model_dir, args.max_voxels, args.request_timeout_s, args.warmup, args.precision) == (
        "m",
        5,
        3.0,
        False,
        "fp32",
    )
    assert args.port is None and args.concurrency is None  # unset flags leave the settings to the environment
    for bad in (["--port", "eighty"], ["--precision", "fp16"], ["--max-voxel-count", "5"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["serve", *bad])


def test_serve_flags_go_through_the_settings_validation(capsys):
    with pytest.raises(SystemExit) as e:
        main(["serve", "--concurrency", "0"])
    assert e.value.code == "occupancy serve: OCCUPANCY_CONCURRENCY must be >= 1, got 0"
    with pytest.raises(SystemExit) as e:
        main(["serve", "--request-timeout", "30", "--liveness-timeout-s", "31"])
    assert "LIVENESS_TIMEOUT_S (31.0) must exceed" in str(e.value.code)


def test_settings_refuse_unknown_variables_treat_empty_ones_as_unset_and_are_frozen():
    s = Settings.from_env({"OCCUPANCY_SIM_CACHE_DIR": "/tmp", "OCCUPANCY_PORT": "9001", "OCCUPANCY_MODEL_DIR": ""})
    assert s.port == 9001 and s.model_dir is None
    # a misspelt variable would leave its setting at the default: OCCUPANCY_APIKEY, a server without a key
    with pytest.raises(SettingsError, match=r"OCCUPANCY_APIKEY: no such setting \(did you mean OCCUPANCY_API_KEY\?\)"):
        Settings.from_env({"OCCUPANCY_APIKEY": "secret", "OCCUPANCY_PORT": "9001"})
    with pytest.raises(SettingsError, match=r"occupancy_request_timeout: .*OCCUPANCY_REQUEST_TIMEOUT_S\?"):
        Settings.from_env({"occupancy_request_timeout": "30"})
    with pytest.raises(SettingsError, match=r"^OCCUPANCY_NO_SUCH_SETTING: no such setting$"):
        Settings.from_env({"OCCUPANCY_NO_SUCH_SETTING": "1"})
    links = {  # a Kubernetes Service named occupancy, the pod setting its own port
        "OCCUPANCY_SERVICE_HOST": "10.0.0.7",
        "OCCUPANCY_SERVICE_PORT": "8000",
        "OCCUPANCY_SERVICE_PORT_HTTP": "8000",
        "OCCUPANCY_PORT_8000_TCP": "tcp://10.0.0.7:8000",
        "OCCUPANCY_PORT_8000_TCP_ADDR": "10.0.0.7",
        "OCCUPANCY_PORT": "8000",
    }
    assert Settings.from_env(links).port == 8000
    assert OTHER_VARIABLES == (FINE_OCCUPANCY_CACHE_ENV,)
    assert Settings.from_env({"OCCUPANCY_PORT": "9001"}, port=9002).port == 9002  # arguments win
    with pytest.raises(SettingsError, match="OCCUPANCY_NO_SUCH_SETTING: no such setting"):
        Settings(no_such_setting=1)  # an argument is no environment: a misspelt one is an error
    with pytest.raises(ValidationError, match="frozen"):
        s.port = 1
    again = Settings.from_env(s.to_env())  # as the workers read them
    assert again.model_dump(exclude={"instance_id"}) == s.model_dump(exclude={"instance_id"})


@pytest.mark.parametrize(
    ("files", "limit"),
    [
        ({"cpu.max": "150000 100000\n"}, 1.5),  # cgroup v2, a container's --cpus 1.5
        ({"cpu.max": "max 100000\n"}, None),
        ({"cpu/cpu.cfs_quota_us": "50000\n", "cpu/cpu.cfs_period_us": "100000\n"}, 0.5),  # cgroup v1
        ({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}, None),
        ({}, None),
    ],
)
def test_a_cgroup_cpu_quota_caps_the_cpu_count(tmp_path, monkeypatch, files, limit):
    """Threads and concurrency follow a container's CPU quota, not only the CPUs the process may run on."""
    import occupancy_service.settings as settings_module

    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(settings_module, "CGROUP_V2_CPU_MAX", tmp_path / "cpu.max")
    monkeypatch.setattr(settings_module, "CGROUP_V1_CPU", tmp_path / "cpu")
    monkeypatch.setattr(settings_module.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert settings_module.cgroup_cpu_limit() == limit
    expected = 4 if limit is None else max(1, int(np.ceil(limit)))
    assert settings_module.cpu_count() == expected
    s = Settings()
    assert s.concurrency == max(1, expected // 2) and s.threads == max(1, expected // s.concurrency)

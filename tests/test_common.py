"""Typed recipes: unknown keys and wrong types are one-line errors naming the key."""

import importlib
import subprocess
import sys
from dataclasses import dataclass
from typing import Literal

import pytest

from workers.common import (BadInput, FolderCheckpointer, check_inputs, cli_result, describe, doc, empty_output, load_recipe, parse,
                            staged, to_dict)


@dataclass(frozen=True)
class Inner:
    rate: float = doc("a rate", 0.5)


@dataclass(frozen=True)
class Outer:
    steps: int = doc("number of steps", 10)
    mode: Literal["a", "b"] = doc("which mode", "a")
    grid: tuple[int, int] = doc("grid size", (2, 2))
    inner: Inner = doc("nested", default_factory=Inner)
    name: str | None = doc("optional name", None)

    def validate(self):
        if self.steps <= 0:
            raise BadInput(f"steps: expected > 0, got {self.steps}")


def test_parse_defaults_and_values():
    o = parse(Outer, {"steps": 3, "grid": [4, 5], "inner": {"rate": 1}}, "cfg")
    assert o == Outer(steps=3, grid=(4, 5), inner=Inner(rate=1.0))
    assert to_dict(o) == {"steps": 3, "mode": "a", "grid": [4, 5], "inner": {"rate": 1.0}, "name": None}


@pytest.mark.parametrize("data, message", [
    ({"stepz": 3}, "cfg.stepz: unknown key"),
    ({"steps": "ten"}, "cfg.steps: expected an integer, got 'ten'"),
    ({"steps": True}, "cfg.steps: expected an integer"),
    ({"mode": "c"}, "cfg.mode: expected one of ['a', 'b']"),
    ({"grid": [1, 2, 3]}, "cfg.grid: expected 2 items"),
    ({"inner": {"rate": "x"}}, "cfg.inner.rate: expected a number"),
    ({"inner": {"rate": float("nan")}}, "cfg.inner.rate: expected a finite number"),
    ({"inner": 3}, "cfg.inner: expected a mapping"),
    ({"steps": -1}, "cfg: steps: expected > 0, got -1"),
])
def test_parse_errors_are_one_line_and_name_the_key(data, message):
    with pytest.raises(BadInput) as e:
        parse(Outer, data, "cfg")
    assert str(e.value).startswith(message)
    assert "\n" not in str(e.value)


def test_describe_lists_docs():
    text = describe(Outer)
    assert "steps (int, default 10): number of steps" in text
    assert "rate (float, default 0.5): a rate" in text


def test_folder_checkpointer_keeps_latest(tmp_path):
    ck = FolderCheckpointer(tmp_path / "ck", keep=2)
    assert ck.latest() is None
    for step in (5, 10, 15):
        src = tmp_path / f"src{step}"
        src.mkdir()
        (src / "state.txt").write_text(str(step))
        ck.save(step, src)
    assert (ck.latest() / "state.txt").read_text() == "15"
    assert len(list((tmp_path / "ck").iterdir())) == 2


def test_load_recipe_file_section_sets_and_flags(tmp_path):
    run_config = tmp_path / "run.yaml"
    run_config.write_text("name: demo\ntrain:\n  steps: 7\n  inner: {rate: 0.25}\n")
    o = load_recipe(Outer, run_config, ["inner.rate=2", "grid=[3, 1]"], section="train", extra={"name": "x", "mode": None})
    assert (o.steps, o.inner.rate, o.grid, o.name, o.mode) == (7, 2.0, (3, 1), "x", "a")
    with pytest.raises(BadInput, match=r"run.yaml.train: unknown key"):  # no section: the whole file is the recipe
        load_recipe(Outer, run_config)
    for sets, message in ((["steps"], "expected KEY=VALUE"), (["steps=ten"], "recipe.steps: expected an integer"),
                          (["steps=3", "steps.deep=1"], "steps is not a mapping"),
                          (["steps=[1"], "value is not valid YAML")):
        with pytest.raises(BadInput, match=message):
            load_recipe(Outer, None, sets)
    (tmp_path / "list.yaml").write_text("- 1\n")
    (tmp_path / "bad.yaml").write_text("a: [\n")
    for name, message in (("list.yaml", "expected a mapping"), ("bad.yaml", "not valid YAML"),
                          ("none.yaml", "cannot read recipe")):
        with pytest.raises(BadInput, match=message):
            load_recipe(Outer, tmp_path / name)


def test_empty_output_staged_and_cli_result(tmp_path, capsys):
    assert empty_output(tmp_path / "a" / "b").is_dir()
    (tmp_path / "a" / "b" / "f").write_text("x")
    with pytest.raises(BadInput, match="not empty"):
        empty_output(tmp_path / "a" / "b")
    with pytest.raises(RuntimeError):
        with staged(tmp_path / "s") as tmp:
            (tmp / "half").write_text("written")
            raise RuntimeError("the stage died")
    assert not (tmp_path / "s").exists() and [p.name for p in tmp_path.iterdir()] == ["a"]  # nothing half-done
    with staged(tmp_path / "s") as tmp:
        (tmp / "done").write_text("ok")
    assert (tmp_path / "s" / "done").read_text() == "ok"
    assert cli_result(lambda: {"b": 2, "a": 1}) == 0 and capsys.readouterr().out == '{"a": 1, "b": 2}\n'

    def bad():
        raise BadInput("x.yaml: steps: expected > 0")
    assert cli_result(bad) == 2 and capsys.readouterr().err == "error: x.yaml: steps: expected > 0\n"


STAGES = ["synth", "sfm", "ingest", "partition", "train_block", "lod_distill", "refine", "bake", "package", "viewer_check"]


@pytest.mark.parametrize("stage", STAGES)
def test_every_stage_has_a_standalone_cli_with_recipe_flags(stage):
    """``python -m workers.X --help`` for every stage, with the shared recipe flags and its keys."""
    out = subprocess.run([sys.executable, "-m", f"workers.{stage}", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--recipe FILE, --config FILE" in out.stdout and "--set KEY=VALUE" in out.stdout
    mod = importlib.import_module(f"workers.{stage}")
    assert all(f"{name} (" in out.stdout for name in mod.Recipe.__dataclass_fields__)


def test_check_inputs_names_the_missing_and_the_unknown():
    check_inputs({"scene": 1, "partition": 2, "child:L0_0_0": 3}, "lod_distill", ["scene", "partition"],
                 prefixes=["child:"])
    with pytest.raises(BadInput, match=r"^bake: missing input 'submodel' \(got \['scene'\]\)$"):
        check_inputs({"scene": 1}, "bake", ["submodel", "scene"])
    with pytest.raises(BadInput, match=r"^package: unknown input 'blocks' \(expected scene, mlp, block:<id>\)$"):
        check_inputs({"scene": 1, "blocks": 2}, "package", ["scene"], ["mlp"], prefixes=["block:"])
    with pytest.raises(BadInput, match="unknown input 'child:x'"):  # a prefix of another stage
        check_inputs({"scene": 1, "child:x": 2}, "train_block", ["scene"])


def test_save_tensors_is_deterministic_and_readable(tmp_path):
    # safetensors writes its metadata map in hash order: the bytes (and so the store digest) of
    # the same tensors would change from process to process
    import subprocess
    import sys

    from safetensors import safe_open

    code = ("import torch, sys; from workers.common import save_tensors; "
            "save_tensors(sys.argv[1], {'b': torch.arange(3.0), 'a': torch.ones(2, 2)}, "
            "{'format': 'x/1', 'block': 'L0_0_0', 'zeta': 'z', 'alpha': 'a'})")
    outs = []
    for i in range(4):
        p = tmp_path / f"{i}.safetensors"
        subprocess.run([sys.executable, "-c", code, str(p)], check=True)
        outs.append(p.read_bytes())
    assert len(set(outs)) == 1
    with safe_open(str(tmp_path / "0.safetensors"), framework="pt") as f:
        assert f.metadata() == {"format": "x/1", "block": "L0_0_0", "zeta": "z", "alpha": "a"}
        assert f.get_tensor("b").tolist() == [0.0, 1.0, 2.0]
        assert f.get_tensor("a").shape == (2, 2)


def test_load_recipe_takes_a_run_config_without_the_section(tmp_path):
    import dataclasses

    from workers.common import load_recipe

    @dataclasses.dataclass
    class R:
        steps: int = 3

    cfg = tmp_path / "run.yaml"
    cfg.write_text("name: x\nsource: {kind: synth}\ntrain: {steps: 9}\n")
    assert load_recipe(R, cfg, section="train").steps == 9
    assert load_recipe(R, cfg, section="bake").steps == 3  # no bake section: defaults
    plain = tmp_path / "recipe.yaml"
    plain.write_text("steps: 5\n")
    assert load_recipe(R, plain, section="bake").steps == 5

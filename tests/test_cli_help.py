"""The command line's self-description: every option of every command has a help text, each
command has examples and the exit statuses in its --help, every RegistrationConfig / MultiConfig
field is reachable (the options are generated from the dataclasses), and `--coarse dust3r` options
are checked before any work starts.

Oracles: argparse's own parser tree (walked, not a list kept here) and dataclasses.fields()."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from photoreg import cli
from photoreg.cli import options
from photoreg.multi.graph import MultiConfig
from photoreg.registration.pipeline import RegistrationConfig

REPO = Path(__file__).resolve().parents[1]


def _commands():
    p = cli.build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return p, sub.choices


def _walk(parser, path=("photoreg",)):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield from _walk(sp, path + (name,))
        elif not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            yield path, a


def test_every_option_has_help():
    missing = [f"{' '.join(path)} {'/'.join(a.option_strings) or a.dest}"
               for path, a in _walk(cli.build_parser()) if not (a.help and a.help.strip())]
    assert not missing, "options without help: " + ", ".join(missing)


def test_every_command_has_examples_and_exit_statuses():
    p, commands = _commands()
    assert len(commands) >= 8
    for name, sp in commands.items():
        text = sp.format_help()
        assert "examples:" in text and f"photoreg {name}" in text.split("examples:")[1], name
        assert "exit status:" in text and "130" in text, name
    assert "exit status:" in p.format_help()


def test_defaults_shown():
    _, commands = _commands()
    text = commands["register"].format_help()
    for f in dataclasses.fields(RegistrationConfig):
        if f.name in ("progress", "seed", "backend"):
            continue
        flag = "--" + f.name.replace("_", "-").replace("-options", "-option")
        assert flag in text, flag
    assert "(default: 0)" in text  # --seed
    assert "(default: 24)" in text  # n_views
    assert "(default: " + ",".join(map(str, RegistrationConfig().refine_widths)) + ")" in text  # from the dataclass
    assert "(default: None)" not in text


def _field_value(f, cls):
    """A command-line value for field f different from its default, and the value it must give."""
    default = getattr(cls(), f.name)
    if isinstance(default, bool):
        return (["--no-" if default else "--"][0] + f.name.replace("_", "-"),), (not default)
    if f.name in ("retrieval",):
        return ("--retrieval", "dinov2"), "dinov2"
    if f.name == "coarse":
        return ("--coarse", "keypoints"), "keypoints"
    if f.name == "scale_stage":
        return ("--scale-stage", "on"), "on"
    if f.name == "generators":
        return ("--generators", "features3d,axes"), ("features3d", "axes")
    if f.name == "joint_refine":
        return ("--joint-refine", "gauss-seidel"), "gauss-seidel"
    if isinstance(default, dict):
        return ("--" + f.name.replace("_", "-")[:-1], "alpha=3"), {"alpha": 3}
    if isinstance(default, tuple):
        v = tuple(type(x)(2 * x + 1) for x in default)
        return ("--" + f.name.replace("_", "-"), ",".join(map(str, v))), v
    if default is None:  # int | None
        return ("--" + f.name.replace("_", "-"), "7"), 7
    v = type(default)(default * 2 + 1)
    return ("--" + f.name.replace("_", "-"), str(v)), v


@pytest.mark.parametrize("cls", [RegistrationConfig, MultiConfig])
def test_every_config_field_is_reachable(cls):
    from photoreg.cli import register as rc

    p = cli.build_parser()
    skip = set(rc._REG_SKIP) if cls is RegistrationConfig else set()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        opt, want = _field_value(f, cls)
        args = p.parse_args(["register", "a.ply", "b.ply", "-o", "out", *opt])
        got = getattr(options.config_from_args(cls, args), f.name)
        assert got == want, (f.name, opt, got)
    # the hand-written ones
    args = p.parse_args(["register", "a.ply", "b.ply", "-o", "o", "--seed", "5", "--backend", "torch", "--quiet"])
    cfg = rc.registration_config(args)
    assert (cfg.seed, cfg.backend, cfg.progress) == (5, "torch", False)


def test_new_dataclass_field_appears_by_itself():
    @dataclasses.dataclass
    class Cfg:
        alpha: float = 0.5
        count: int | None = None
        flag: bool = False
        widths: tuple = (1, 2)

    p = options.Parser(prog="x")
    options.add_config_options(p, Cfg, {"alpha": "the alpha"})
    assert not [a for a in p._actions if not a.help]
    args = p.parse_args(["--alpha", "0.25", "--count", "none", "--flag", "--widths", "3,4"])
    assert options.config_from_args(Cfg, args) == Cfg(0.25, None, True, (3, 4))
    assert options.config_from_args(Cfg, p.parse_args([])) == Cfg()
    with pytest.raises(SystemExit) as e:
        p.parse_args(["--alpha", "nan"])
    assert e.value.code == 2


def _tiny_models(tmp_path):
    import torch
    from photoreg.io.ply import write_ply
    from photoreg.model import GaussianModel

    g = torch.Generator().manual_seed(0)
    paths = []
    for k in range(2):
        n = 200
        m = GaussianModel(means=torch.randn(n, 3, generator=g), quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                          log_scales=torch.full((n, 3), -3.0), opacity_logits=torch.zeros(n),
                          sh=0.3 * torch.randn(n, 1, 3, generator=g))
        path = tmp_path / f"m{k}.ply"
        write_ply(m, path)
        paths.append(str(path))
    return paths


def test_dust3r_options_checked_before_any_work(tmp_path, capsys, monkeypatch):
    from photoreg.cli import register as rc

    a, b = _tiny_models(tmp_path)

    def no_work(paths):  # the oracle for "before any work": no model is read
        raise AssertionError(f"models read before the options were checked: {paths}")

    monkeypatch.setattr(rc, "_load_models", no_work)
    out = tmp_path / "out"
    cases = [
        ([], "--dust3r-repo"),
        (["--dust3r-repo", str(tmp_path / "nope")], "not a directory"),
        (["--dust3r-repo", str(tmp_path)], "dust3r/inference.py"),
    ]
    fake = tmp_path / "dust3r_checkout"
    (fake / "dust3r").mkdir(parents=True)
    (fake / "dust3r" / "inference.py").write_text("")
    cases += [(["--dust3r-repo", str(fake)], "--dust3r-checkpoint"),
              (["--dust3r-repo", str(fake), "--dust3r-checkpoint", str(tmp_path / "x.pth")], "file not found")]
    for extra, needle in cases:
        code = cli.main(["register", a, b, "-o", str(out), "--quiet", "--coarse", "dust3r", *extra])
        err = capsys.readouterr().err
        assert code == 2 and needle in err and err.count("\n") == 1, (extra, err)
        assert not out.exists()
    code = cli.main(["register", a, b, "-o", str(out), "--quiet", "--dust3r-repo", str(fake)])
    assert code == 2 and "needs --coarse dust3r" in capsys.readouterr().err


def test_python_dash_m():
    r = subprocess.run([sys.executable, "-m", "photoreg", "--help"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and "exit status:" in r.stdout and "register" in r.stdout
    r = subprocess.run([sys.executable, "-m", "photoreg", "--version"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("photoreg ")


def _listed(parser):
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [(a.dest, a.help) for a in sub._choices_actions]


def test_help_imports_no_torch():
    """`photoreg --help` and `photoreg COMMAND --help` answer without importing torch (1-3 s): the
    top-level listing has the same names and help in the same order as the full parser (the oracle),
    and a command given builds its own options in full."""
    code = ("import sys\nfrom photoreg.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "False", r.stdout + r.stderr
    assert "register" in r.stdout and "exit status:" in r.stdout
    for command in cli.COMMANDS:  # each command's own --help builds its options from torch-free modules
        r = subprocess.run([sys.executable, "-c", code.replace("['--help']", f"[{command!r}, '--help']")], cwd=REPO,
                           capture_output=True, text=True)
        assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "False", (command, r.stdout[-300:], r.stderr)
        assert command in r.stdout
    assert _listed(cli.build_parser("")) == _listed(cli.build_parser())
    _, full = _commands()
    for name in full:
        one = cli.build_parser(name)
        sub = next(a for a in one._actions if isinstance(a, argparse._SubParsersAction))
        assert sub.choices[name].format_help() == full[name].format_help(), name

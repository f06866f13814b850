"""`mjxlab query`: ask the ground-truth query API (query.py) about a sampled tabletop scene.

Registered in `mjxlab.registry.COMMANDS`; the CLI hands it its arguments.
"""

from __future__ import annotations

import argparse
import json

from mjxlab.errors import ConfigError
from mjxlab.tasks.tabletop import scenes

from . import query

HELP = """Ask the ground-truth query API (tasks/field_graph/query.py) about a sampled tabletop scene.

questions (objects are scene slots, -1 is the table; points are world metres):
  scene                        list the objects (shape, material, size, pose, mass, support)
  sdf X Y Z                    signed distance to the nearest object
  normal X Y Z                 outward surface normal of the nearest object
  material X Y Z [DX DY DZ]    material there (along direction D if given)
  grasp_band I                 F_min = m g / (2 mu), F_max = F_crush
  support_chain I              I -> ... -> table (-1), from the MJX contacts
  contact_response A B [N]     max static friction mu N and Hertz / flat-punch deformation
  what_if_remove I             remove I, step MJX, report which objects fall

The scene is sampled from --scene-seed and settled in MJX first (tens of seconds of compilation
on CPU); --settle-steps 0 skips MJX and uses the generator's poses and support tree."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjxlab query", description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("question", choices=list(query.CLI_ARITY))
    p.add_argument("args", nargs="*", help="the question's numbers (see above)")
    p.add_argument("--scene-seed", type=int, default=0)
    p.add_argument("--max-objects", type=int, default=4)
    p.add_argument("--min-objects", type=int, default=2)
    p.add_argument("--stack-prob", type=float, default=0.7)
    p.add_argument("--settle-steps", type=int, default=60, help="MJX steps of 4 ms before answering (0: no MJX)")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    cfg = scenes.SceneConfig(max_objects=args.max_objects, min_objects=min(args.min_objects, args.max_objects),
                             stack_prob=args.stack_prob, settle_steps=args.settle_steps)
    try:
        numbers = [float(a) for a in args.args]
        answer = query.answer_cli(args.question, numbers, args.scene_seed, cfg)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    print(json.dumps(answer, indent=1))
    return 0

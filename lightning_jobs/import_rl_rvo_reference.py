#!/usr/bin/env python
"""Convert the reference's pre-trained RL-RVO policy into a policy file of this project.

    curl -L -o pre_train.pt https://github.com/hanruihua/rl_rvo_nav/raw/main/rl_rvo_nav/pre_trained_model/pre_trained/pre_train.pt
    python lightning_jobs/import_rl_rvo_reference.py --source pre_train.pt

The paper ran RL-RVO as "a pretrained reinforcement learning policy": the weights that
``hanruihua/rl_rvo_nav`` ships (MIT licence, Ruihua Han 2022), trained there on 10 circular
differential-drive robots of radius 0.2 m. This job reads that file without the reference's
package (``rl_rvo.reference_state_dict``), checks it against our ``RVOActorCritic`` (the same
architecture), and writes ``{"algo": "rl_rvo", "state_dict", "options", "source"}`` to ``--out``
(default: the shipped ``srl_mpc_tensordict/checkpoints/rl_rvo_reference.pt``, which
``make_controller("rl_rvo_reference")`` loads).

The stored options are the reference's test-time conventions (``rl_rvo.REFERENCE_OPTIONS``)
plus ``--sensing-range-m`` (default the protocol's 3 m; the reference's neighbour region is
4 m). ``docs/learned_baselines.md`` has what each of them does to the scores.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", required=True, help="the reference's pre_train.pt")
    p.add_argument("--out", default=str(ROOT / "srl_mpc_tensordict" / "checkpoints"
                                        / "rl_rvo_reference.pt"))
    p.add_argument("--sensing-range-m", type=float, default=None,
                   help="the range the policy reads neighbours within [m] (default: the "
                        "protocol's SENSING_RANGE_M)")
    return p.parse_args(argv)


def main(argv=None) -> Path:
    args = parse_args(argv)
    import torch

    from srl_mpc_tensordict.config import SENSING_RANGE_M
    from srl_mpc_tensordict.modules.baselines import rl_rvo as R

    source = Path(args.source)
    if not source.is_file():
        raise FileNotFoundError(f"--source={str(source)!r} does not exist; download it from "
                                f"{R.REFERENCE_URL}")
    rng = SENSING_RANGE_M if args.sensing_range_m is None else args.sensing_range_m
    if not rng > 0:
        raise ValueError(f"--sensing-range-m={rng} must be > 0")
    state = R.reference_state_dict(source)
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"algo": "rl_rvo", "state_dict": state,
                "options": {"sensing_range_m": float(rng), **R.REFERENCE_OPTIONS},
                "source": {"url": R.REFERENCE_URL, "sha256": digest,
                           "licence": "MIT, Copyright (c) 2022 Ruihua Han",
                           "trained": "rl_rvo_nav: 10 circular diff-drive robots, radius 0.2 m"}},
               out)
    print(f"wrote {out} (source sha256 {digest[:12]}…)")
    return out


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)

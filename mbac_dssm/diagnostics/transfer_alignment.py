"""Does a transferred pendulum agent's latent space mean what its base's does?

    python -m mbac_dssm.diagnostics transfer_alignment runs/curriculum/pixels --episodes 8

Reads the run's ``checkpoint.pt`` (or a checkpoint) and its base (the run's ``--init-from``
checkpoint, or ``--base``), plays ``--episodes`` random-action episodes of ``--steps`` decisions
from random states (uniform angle and velocity) in the run's env, filters them with both models
(the base reads the true cos θ, sin θ) and prints
:func:`mbac_dssm.evaluation.metrics.latent_alignment` (through
:func:`mbac_dssm.agents.transfer.transfer_alignment`): how well the run's z equals the base's (an
actor, critic and reward model carried over from the base act correctly only there), the best
affine map's R², and the angle the base's decoder reads from either z.
"""
from __future__ import annotations

from pathlib import Path

from mbac_dssm.agents.transfer import transfer_alignment
from mbac_dssm.diagnostics.common import diagnostic_parser


def main(argv: list[str] | None = None) -> None:
    parser = diagnostic_parser(__name__, __doc__)
    parser.add_argument("run", help="an MBAC run folder (or checkpoint) on a pendulum task")
    parser.add_argument("--base", help="the base checkpoint (default: the run's --init-from)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100, help="decisions per episode")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    path = Path(args.run)
    try:
        out = transfer_alignment(path / "checkpoint.pt" if path.is_dir() else path, args.base,
                                 episodes=args.episodes, steps=args.steps, seed=args.seed)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from None
    print(f"{args.run} ({args.episodes} random-action episodes of {args.steps} decisions from "
          "random states)")
    print(f"  z = z_base as is (identity R²): {out['identity_r2']:.3f}")
    print(f"  best affine map z → z_base, R²: {out['linear_r2']:.3f}")
    print(f"  angle read by the base's decoder, mean |error|: {out['angle_err']:.1f}° from z, "
          f"{out['base_angle_err']:.1f}° from z_base")
    print(f"  y means at the frame encoder's Tanh bounds: {out['y_saturation']:.1%}")


if __name__ == "__main__":
    main()

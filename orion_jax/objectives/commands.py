"""``orion objectives-demo``: train a tiny encoder with the ORION loss and print the table."""

from __future__ import annotations


def register(subparsers) -> None:
    """Add the objectives subcommands to the ``orion`` parser."""
    demo = subparsers.add_parser(
        "objectives-demo",
        help="tiny MLP on synthetic ordinal data shaped by ORION / NC-ETF / CE (CPU seconds)",
    )
    demo.add_argument("--steps", type=int, default=300, help="training steps")
    demo.add_argument("--seed", type=int, default=0, help="PRNG seed")
    demo.add_argument("--num-bins", type=int, default=5, help="K ordinal bins (OOV is class K)")
    demo.add_argument("--dim", type=int, default=16, help="feature dimension")
    demo.add_argument("--log-every", type=int, default=25, help="steps between table rows")
    demo.add_argument(
        "--objective", default="orion", choices=("orion", "nc_etf", "ce"), help="loss to train"
    )
    demo.set_defaults(func=_objectives_demo)


def _objectives_demo(args) -> int:
    from orion_jax.objectives.demo import run_objectives_demo

    run_objectives_demo(
        steps=args.steps,
        seed=args.seed,
        num_bins=args.num_bins,
        dim=args.dim,
        log_every=args.log_every,
        objective=args.objective,
        verbose=True,
    )
    return 0

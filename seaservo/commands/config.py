"""``seaservo config show``: the effective configuration and where each value came from."""

from __future__ import annotations

import argparse

from seaservo.commands._common import add_config_arguments, config_layers, print_json

HELP = (
    "Show the configuration a command would run with: the defaults, then the files of"
    " $SEASERVO_CONFIG, then each --config in order, then --set, with the layer that set"
    " each value (checked as any command checks it: a refused layer exits 2, named)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``seaservo config``."""
    parser.add_argument("action", choices=["show"], help="what to do: show")
    add_config_arguments(parser)
    parser.add_argument(
        "--changed", action="store_true", help="only the values a layer set (not the defaults)"
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help='print {"config": ..., "sources": {key: layer}, "layers": [...]} as JSON',
    )


def run(args: argparse.Namespace) -> int:
    """Print the effective config (TOML with the source of each value, or JSON); return 0,
    or 2 (raised as ConfigError) for a refused layer."""
    import msgspec

    from common.config_layers import DEFAULTS, build_layered, dotted
    from seaservo.procs import nested, toml_text

    layers = config_layers(args)
    cfg, _, origin = build_layered(layers)
    values = dotted(msgspec.to_builtins(cfg))
    sources = {key: origin.get(key, DEFAULTS) for key in values}
    if args.changed:
        values = {k: v for k, v in values.items() if k in origin}
    if args.json:
        print_json(
            {
                "config": nested(values),
                "sources": {k: sources[k] for k in values},
                "layers": [DEFAULTS, *(layer.source for layer in layers)],
            }
        )
        return 0
    order = " < ".join([DEFAULTS, *(layer.source for layer in layers)])
    print(f"# effective configuration ({order}); each value's layer after it")
    print(toml_text(nested(values), comments={k: sources[k] for k in values}), end="")
    return 0

"""Which runs train the paper's algorithm: PAPER_VALUES and departures()."""

import dataclasses

from physmbrl.agents.mbrl.config import PAPER_VALUES, MBRLConfig, departures


def test_every_departure_is_a_config_field_whose_default_is_the_papers():
    fields = {f.name: f.default for f in dataclasses.fields(MBRLConfig)}
    assert PAPER_VALUES and all(fields[k] == v for k, v in PAPER_VALUES.items())
    assert departures(MBRLConfig().to_dict()) == ""


def test_departures_name_the_flags_a_run_set():
    assert departures({}) == ""  # a config from before the options: the paper's
    assert departures({"followable_only": True}) == "--followable-only"
    assert departures({"critic_huber": 1.0}) == "--critic-huber 1"
    assert departures({"bounded_returns": True}) == "--bounded-returns"
    assert departures({"bounded_speeds": True, "critic_huber": 0.0}) == "--bounded-speeds"
    assert departures({"followable_only": True, "critic_huber": 0.25, "seed": 3}) == "--followable-only --critic-huber 0.25"
    # the flags parse back to the same config
    from physmbrl.cli import build_parser

    args = build_parser().parse_args(["train", "acrobot", *"--followable-only --critic-huber 0.25".split()])
    assert (args.followable_only, args.critic_huber) == (True, 0.25)

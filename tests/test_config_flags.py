"""Command-line flags generated from config dataclasses (opted_common.config_flags)."""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import pytest

from opted_common.config_flags import add_config_flags, config_values, given_values


@dataclass(frozen=True)
class Toy:
    rate_hz: float = field(default=10.0, metadata={'doc': 'Hz, how often'})
    steps: int = field(default=3, metadata={'doc': 'how many'})
    mode: str = field(default='fast', metadata={'doc': "'fast' or 'slow'"})
    strict: bool = field(default=False, metadata={'doc': 'refuse odd input'})


def _parser(**kwargs) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='toy')
    add_config_flags(p, Toy, **kwargs)
    return p


def test_every_field_becomes_a_typed_flag_with_its_default_and_doc():
    p = _parser(choices={'mode': ('fast', 'slow')})
    assert config_values(p.parse_args([]), Toy) == {'rate_hz': 10.0, 'steps': 3, 'mode': 'fast',
                                                    'strict': False}
    args = p.parse_args(['--rate-hz', '2.5', '--steps', '7', '--mode', 'slow', '--strict'])
    assert Toy(**config_values(args, Toy)) == Toy(2.5, 7, 'slow', True)
    assert isinstance(args.steps, int) and isinstance(args.rate_hz, float)
    assert 'Hz, how often' in p.format_help() and 'refuse odd input' in p.format_help()
    assert p.parse_args(['--no-strict']).strict is False


def test_choices_names_and_defaults_are_enforced(capsys):
    p = _parser(names=['steps', 'mode'], defaults={'steps': 5}, choices={'mode': ('fast', 'slow')})
    assert config_values(p.parse_args([]), Toy, ['steps', 'mode']) == {'steps': 5, 'mode': 'fast'}
    with pytest.raises(SystemExit):
        p.parse_args(['--mode', 'medium'])
    assert "invalid choice: 'medium'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        p.parse_args(['--rate-hz', '1'])              # not among `names`
    with pytest.raises(ValueError, match="Toy has no field 'speed'"):
        _parser(names=['speed'])


def test_unset_flags_are_told_apart_from_given_ones():
    p = _parser(prefix='toy_', unset_default=True)
    args = p.parse_args(['--toy-steps', '4', '--no-toy-strict'])
    assert given_values(args, Toy, prefix='toy_') == {'steps': 4, 'strict': False}
    assert config_values(args, Toy, prefix='toy_')['rate_hz'] is None

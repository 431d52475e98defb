"""The ``>>>`` examples of the environments' docstrings run as written."""

import doctest

import pytest

import pkm_env.env
import pkm_env.vector_env


@pytest.mark.parametrize("module", [pkm_env.env, pkm_env.vector_env], ids=lambda m: m.__name__)
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0, result

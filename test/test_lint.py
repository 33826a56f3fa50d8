"""ament's linters over the package, tests and benchmarks (flake8 and pep257)."""

import pytest

from conftest import REPO


@pytest.mark.linter
def test_flake8():
    from ament_flake8.main import main_with_errors
    paths = ('rangereg_ros', 'test', 'bench', 'setup.py')
    rc, errors = main_with_errors(argv=[str(REPO / p) for p in paths])
    assert rc == 0, 'flake8 found %d errors:\n%s' % (len(errors), '\n'.join(errors))


@pytest.mark.linter
def test_pep257():
    from ament_pep257.main import main
    rc = main(argv=[str(REPO / 'rangereg_ros'), str(REPO / 'test')])
    assert rc == 0, 'pep257 found code style errors'

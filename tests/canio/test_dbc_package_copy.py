"""The DBC shipped inside the package (for wheel installs) is the repository's DBC: one
file, src/bevhil/data/bevhil.dbc, which dbc/bevhil.dbc links to."""

from pathlib import Path

from bevhil.canio.dbcpath import PACKAGE_DBC_DIR, REPO_DBC_DIR


def test_the_checkouts_dbc_is_the_package_file():
    link = REPO_DBC_DIR / "bevhil.dbc"
    assert link.is_symlink(), "dbc/bevhil.dbc: expected a link to src/bevhil/data/bevhil.dbc"
    assert link.resolve() == (PACKAGE_DBC_DIR / "bevhil.dbc").resolve()
    assert Path(REPO_DBC_DIR).name == "dbc"

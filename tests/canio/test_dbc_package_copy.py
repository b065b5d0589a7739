"""The DBC shipped inside the package (for wheel installs) is the repository's DBC."""

from pathlib import Path

from bevhil.canio.dbcpath import PACKAGE_DBC_DIR, REPO_DBC_DIR


def test_package_copy_of_the_dbc_is_identical():
    repo = (REPO_DBC_DIR / "bevhil.dbc").read_bytes()
    assert (PACKAGE_DBC_DIR / "bevhil.dbc").read_bytes() == repo, (
        "src/bevhil/data/bevhil.dbc differs from dbc/bevhil.dbc: copy it again")
    assert Path(REPO_DBC_DIR).name == "dbc"

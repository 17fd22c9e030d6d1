from difik.cli import main


def test_check_agrees(capsys):
    assert main(["check", "ur5", "--n", "20"]) == 0
    assert "Pinocchio" in capsys.readouterr().out


def test_fk_wrong_width_is_a_clear_error(capsys):
    assert main(["fk", "panda", "0", "0"]) == 2
    assert "dof = 7" in capsys.readouterr().err


def test_robots_lists_names(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "panda" in out and "planar_3link" in out

from service.eval.tables import failure_modes


def record(rre, up, found=True):
    return {"rre_deg": rre, "up_error_deg": up, "found": found}


def test_failure_modes_split_the_wrong_poses_by_where_the_up_axis_went():
    records = [
        record(3.0, 2.0),  # right
        record(15.0, 14.0),  # right: at the threshold
        record(90.0, 89.0),  # lying on its side
        record(178.0, 177.0),  # upside down (also tilted)
        record(179.0, 1.0),  # upright, half-turned
        record(None, None, found=False),  # no pose
    ]
    modes = failure_modes(records)
    assert modes == {
        "threshold_deg": 15.0,
        "wrong": 4,
        "not_found": 1,
        "tilted": 2,
        "upside_down": 1,
        "turned": 1,
    }
    assert modes["wrong"] == modes["tilted"] + modes["turned"] + modes["not_found"]


def test_records_from_before_the_up_error_have_no_failure_modes():
    assert failure_modes([{"rre_deg": 40.0, "found": True}]) is None

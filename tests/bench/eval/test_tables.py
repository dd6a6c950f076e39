from bench.eval.tables import failure_modes


def record(rre, up, found=True, scd=0.02, scd_truth=None, other=None):
    return {
        "rre_deg": rre,
        "up_error_deg": up,
        "found": found,
        "scd": scd,
        "scd_truth": scd_truth,
        "rre_other_poses_deg": other,
    }


def test_failure_modes_split_the_wrong_poses_by_where_the_up_axis_went():
    records = [
        record(3.0, 2.0),  # right
        record(15.0, 14.0),  # right: at the threshold
        record(90.0, 89.0, scd_truth=0.03),  # lying on its side; the truth fits worse
        record(178.0, 177.0, scd_truth=0.01),  # upside down (also tilted); the truth fits better
        record(179.0, 1.0, scd_truth=0.05, other=2.0),  # upright, half-turned; a right runner-up
        record(None, None, found=False, scd=None),  # no pose
    ]
    modes = failure_modes(records)
    assert modes == {
        "threshold_deg": 15.0,
        "wrong": 4,
        "not_found": 1,
        "tilted": 2,
        "upside_down": 1,
        "turned": 1,
        "right_among_other_poses": 1,
        "truth_fits_worse": 2,
    }
    assert modes["wrong"] == modes["tilted"] + modes["turned"] + modes["not_found"]


def test_records_from_before_the_up_error_have_no_failure_modes():
    assert failure_modes([{"rre_deg": 40.0, "found": True}]) is None

import numpy as np
import pytest

from service.catalog import model_files


def write_clouds(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        np.save(folder / name, np.random.default_rng(len(name)).normal(size=(64, 3)))


def test_a_flat_folder_gives_its_shape_files_sorted_by_name(tmp_path):
    write_clouds(tmp_path, ["b.npy", "a.npy"])
    (tmp_path / "notes.txt").write_text("not a shape")
    assert [p.name for p in model_files(tmp_path)] == ["a.npy", "b.npy"]


def test_pointflows_train_val_test_layout_gives_every_split_sorted_by_name(tmp_path):
    synset = tmp_path / "03001627"
    write_clouds(synset / "train", ["c.npy", "a.npy"])
    write_clouds(synset / "val", ["d.npy"])
    write_clouds(synset / "test", ["b.npy"])
    files = model_files(synset)
    assert [p.name for p in files] == ["a.npy", "b.npy", "c.npy", "d.npy"]
    assert {p.parent.name for p in files} == {"train", "val", "test"}


def test_a_folder_with_shapes_of_its_own_ignores_its_sub_folders(tmp_path):
    write_clouds(tmp_path, ["a.npy"])
    write_clouds(tmp_path / "old", ["b.npy"])
    assert [p.name for p in model_files(tmp_path)] == ["a.npy"]


def test_one_id_in_two_sub_folders_is_refused_naming_both(tmp_path):
    write_clouds(tmp_path / "train", ["a.npy"])
    write_clouds(tmp_path / "test", ["a.npy"])
    with pytest.raises(ValueError, match="two files give the cad_id 'a'") as err:
        model_files(tmp_path)
    assert "train" in str(err.value) and "test" in str(err.value)


def test_a_missing_folder_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a folder"):
        model_files(tmp_path / "nowhere")

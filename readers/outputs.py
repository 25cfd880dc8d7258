"""Readers of the declared outputs several stages read. Each takes a read handle
(``pipeline.catalog.Artifact``) on an upstream version and returns plain arrays and rows, so a
damaged file is reported with its path by the handle."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

import numpy as np
import pyarrow as pa

from kitti.formats import (
    KittiLayout,
    read_calib,
    read_disparity_png,
    read_image,
    read_label,
    read_png_uint16,
    write_image,
)
from kitti.geometry import Boxes3D
from kitti.instances import Instances, box2d_columns
from networks.configs import Box3DConfig, IDispNetConfig, StereoMaskRCNNConfig
from pipeline.catalog import Artifact, ArtifactError, MissingArtifactError
from shape_prior.fitting import to_basis_frame
from shape_prior.meshes import MeshReadError, read_mesh
from shape_prior.pca import ShapeBasis
from viz.previews import colorize, detections_3d_frame, loss_curves, pseudo_gt_frame

if TYPE_CHECKING:  # the loaders import torch when they are called: readers serve torch-free stages too
    from networks.box3d import Box3DNet
    from networks.idispnet import IDispNet
    from networks.smrcnn import StereoMaskRCNN


def kitti_root(dataset: Artifact) -> Path:
    """The KITTI root a published ``dataset`` version indexes: synth-data's version (found through
    the store, so a moved store still resolves) or the real root it was given."""
    info = dataset.json("dataset")
    if info["source"] == "synthetic":
        return dataset.input("synth-data").kitti_root()
    return Path(info["root"])


def frames(dataset: Artifact, ok_only: bool = False) -> list[dict]:
    """The dataset's frame rows; ``ok_only`` keeps those whose status is ``ok``, the ones later
    stages work on."""
    rows = dataset.rows("frames")
    return [f for f in rows if f["status"] == "ok"] if ok_only else rows


def frames_of_split(dataset: Artifact, split: str) -> list[dict]:
    """The dataset's ``ok`` frames in ``split`` (a frame may belong to several, comma-separated;
    ``"all"``: every frame)."""
    rows = frames(dataset, ok_only=True)
    return rows if split == "all" else [f for f in rows if split in (f["split"] or "").split(",")]


def frame_ids(stage_output: Artifact) -> set[str]:
    """The image ids of a per-frame stage's ``frames`` table (the frames it covered, any status)."""
    return set(stage_output.table("frames", columns=["image_id"]).column("image_id").to_pylist())


def image_ids_of_splits(dataset: Artifact, splits: Sequence[str]) -> list[str]:
    """The sorted ids of the dataset's ``ok`` frames in any of ``splits``."""
    return sorted({f["image_id"] for split in splits for f in frames_of_split(dataset, split)})


def load_models(cad: Artifact) -> list[dict]:
    """cad-library's model rows."""
    return cad.rows("models")


def load_mesh(cad: Artifact, row: dict) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a usable model (a ``models`` row)."""
    name = Path(row["file"]).name
    try:
        return cad.read("meshes", name, read_mesh)
    except MeshReadError as err:
        raise ArtifactError(f"{cad.path('meshes', name)}: unreadable mesh ({err}); "
                            f"`disprcnn verify {cad.ref}` checks the version's files") from err


def load_basis(basis: Artifact) -> ShapeBasis:
    """The shape basis of a shape-basis version (cached per process: per-item stages load it per chunk)."""
    return basis.read("shape_basis", None, ShapeBasis.load_cached)


def load_disparity(maps: Artifact, image_id: str) -> np.ndarray:
    """A published HxW float32 disparity map in pixels, 0 = invalid.

    Raises MissingArtifactError (a FileNotFoundError) for a frame without a map: its status in
    the stage's frames table says why."""
    return maps.read("disparity", image_id, read_disparity_png)


def disparity_preview(maps: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    """The left image above its colour-mapped disparity (black = invalid); predict-fullframe's too."""
    rows = {r["image_id"]: r for r in maps.rows("frames")}
    if item is None:
        item = next((i for i, r in rows.items() if r["status"] == "ok"), None)
        if item is None:
            raise ValueError(f"{maps.ref}: no frame has a disparity map")
    elif item not in rows:
        raise ValueError(f"{maps.ref}: no frame {item!r}")
    elif rows[item]["status"] != "ok":
        raise ValueError(f"frame {item} has no disparity map: {rows[item]['status']}: {rows[item].get('error', '')}")
    image = read_image(KittiLayout(kitti_root(maps.input("dataset"))).image_2(item))
    disp = load_disparity(maps, item)
    if png.suffix.lower() != ".png":
        raise ValueError(f"preview path {png} must end in .png")
    write_image(png, np.concatenate([image, colorize(disp, invalid=disp <= 0)], axis=0))


def load_instances(fit: Artifact, image_ids: list[str] | None = None) -> Instances:
    """fit-shapes' instance table, all of it or the rows of ``image_ids``."""
    filters = None if image_ids is None else [("image_id", "in", list(image_ids))]
    return Instances.from_table(fit.table("instances", filters=filters))


def in_basis_frame(row: dict, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A fit-shapes instance row's points (object frame) and box (h, w, l) as its fit saw them."""
    return to_basis_frame(points, (row["h"], row["w"], row["l"]), row["shape_scale"])


def load_points(fit: Artifact, image_id: str) -> dict[int, np.ndarray]:
    """Label line -> the object-frame points that instance was fitted to."""
    z = fit.npz("points", image_id)
    pts, off, lines = z["points"], z["offsets"], z["lines"]
    return {int(ln): pts[off[i]:off[i + 1]] for i, ln in enumerate(lines)}


def load_pseudo_gt(render: Artifact, image_id: str) -> tuple[np.ndarray, np.ndarray]:
    """(disparity float32, instance uint16) of one frame of a render-pseudo-gt version."""
    z = render.npz("pseudo_gt", image_id)
    return z["disparity"], z["instance"]


def pseudo_gt_preview(render: Artifact, png: Path, item: str | None = None) -> None:
    """A frame's image, pseudo-GT disparity and masks with its boxes (render-pseudo-gt, evaluate)."""
    root = kitti_root(render.input("dataset"))
    if item is None:
        item = max(render.rows("frames"), key=lambda f: (f["instances_rendered"], f["object_pixels"]))["image_id"]
    rows = render.rows("instances", filters=[("image_id", "=", item)])
    disparity, instance = load_pseudo_gt(render, item)
    pseudo_gt_frame(root, item, disparity, instance, rows, png)


def pseudo_gt_instances(render: Artifact) -> dict[str, Instances]:
    """render-pseudo-gt's instance table, split by frame."""
    return Instances.from_table(render.table("instances")).by_frame()


def training_preview(trained: Artifact, png: Path, item: str | None = None, instance: str | None = None) -> None:
    """The training log's curves."""
    trained.read("log", None, lambda path: loss_curves(path, png))


def load_network(trained: Artifact, device: str = "cpu") -> tuple[IDispNetConfig, IDispNet]:
    """The trained network of a published train-idisp (or train-fullframe) version, in eval mode."""
    from networks.idispnet import IDispNet

    raw = trained.json("network")
    config = IDispNetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
    return config, _trained(trained, IDispNet.from_config(config), device)


def _trained(trained: Artifact, model, device: str):
    """``model`` with the weights of the version's newest checkpoint, in eval mode."""
    from networks.training import latest_checkpoint_in, load_model_weights

    checkpoint = latest_checkpoint_in(trained.folder("checkpoints"))
    if checkpoint is None:
        raise MissingArtifactError(f"{trained.folder('checkpoints')}: no checkpoint ({trained.ref})")
    load_model_weights(model, checkpoint)  # a CheckpointError names the file
    return model.to(device).eval()


def load_detector(trained: Artifact, device: str = "cpu") -> tuple[StereoMaskRCNNConfig, StereoMaskRCNN]:
    """The stereo Mask R-CNN of a published train-smrcnn version, in eval mode."""
    from networks.smrcnn import StereoMaskRCNN

    config = StereoMaskRCNNConfig.from_dict(trained.json("network"))
    return config, _trained(trained, StereoMaskRCNN(config), device)


def load_box3d(trained: Artifact, device: str = "cpu") -> tuple[Box3DConfig, Box3DNet]:
    """The 3D detector of a published train-box3d version, in eval mode."""
    from networks.box3d import Box3DNet

    config = Box3DConfig(**trained.json("network"))
    return config, _trained(trained, Box3DNet(config), device)


def instance_clouds(predictions: Artifact, image_id: str) -> dict[int, np.ndarray]:
    """Label line -> the instance's points (M, 3) rect, float64, of one frame of predict-idisp."""
    z = predictions.npz("predictions", image_id)
    points, lines = z["points"].astype(np.float64), z["point_line"]
    order = np.argsort(lines, kind="stable")
    uniq, start = np.unique(lines[order], return_index=True)
    parts = np.split(points[order], start[1:]) if len(uniq) else []
    return {int(line): part for line, part in zip(uniq, parts)}


# The instance table of every detected-RoI cloud stage (predict-idisp-detected, clouds-*).
DETECTED_INSTANCES_SCHEMA = pa.schema(
    [("image_id", pa.string()), ("line", pa.int64()), ("status", pa.string()), ("reason", pa.string()),
     ("points", pa.int64()), ("mean_disparity", pa.float64()), ("median_depth", pa.float64()),
     ("score_2d", pa.float64())] + [(c, pa.float64()) for c in box2d_columns("left")])


def preview_item(artifact: Artifact, choices: list[dict], item: str | None, key: Callable[[dict], Any],
                 known: set[str] | None = None) -> str:
    """The frame a preview shows: ``item`` when it is among ``known`` (default: the ids of
    ``choices``), else an error naming the version; with no ``item``, the first frame of ``choices``
    with the largest ``key(row)``."""
    if item is None:
        if not choices:
            raise ValueError(f"{artifact.ref}: no frame to preview")
        return max(choices, key=key)["image_id"]
    if item not in (known if known is not None else {f["image_id"] for f in choices}):
        raise ValueError(f"{artifact.ref}: no frame {item!r}")
    return item


# A predicted 3D box in predict-box3d's tables: centre (rect frame), size, heading.
BOX_COLUMNS = ("x", "y", "z", "h", "w", "l", "ry")


def box3d_frame_preview(predicted: Artifact, png: Path, item: str | None = None, instance: str | None = None, *,
                        clouds: str) -> None:
    """The frame's GT and predicted 3D boxes on the left image and in a bird's-eye view with its
    instance points from stage ``clouds`` (a preview for a person: it reads the labels, predict-box3d
    never does)."""
    item = preview_item(predicted, predicted.rows("frames"), item, lambda f: (f["boxes"], f["image_id"]))
    layout = KittiLayout(kitti_root(predicted.input("dataset")))
    labels = read_label(layout.label_2(item)) if layout.label_2(item).exists() else []
    gt = Boxes3D.from_labels([r for r in labels if r.type == "Car"]).array
    rows = [r for r in predicted.rows("boxes", filters=[("image_id", "=", item)]) if r["status"] == "ok"]
    pred = np.array([[r[k] for k in BOX_COLUMNS] for r in rows], float).reshape(-1, 7)
    cloud_of = instance_clouds(predicted.input(clouds), item)
    points = np.concatenate(list(cloud_of.values())) if cloud_of else np.zeros((0, 3))
    detections_3d_frame(read_image(layout.image_2(item)), read_calib(layout.calib(item)), item, gt,
                        pred, np.array([r["score"] for r in rows], float), points, png)


def detected_rois(predicted: Artifact, image_ids: Sequence[str], min_score: float) -> dict[str, list[dict]]:
    """predict-2d's detections of ``image_ids`` scoring at least ``min_score``, per frame, best first,
    as RoI rows: ``line`` = the detection's value in the frame's mask PNG (rank + 1), ``score_2d``,
    the left and right boxes (as ``roi_left_*`` / ``roi_right_*``, the names crop-and-align reads)
    and ``pixels`` (its mask's)."""
    table = predicted.table("detections", filters=[("image_id", "in", list(image_ids))])
    out: dict[str, list[dict]] = {}
    for r in table.to_pylist():
        if r["score"] < min_score:
            continue
        row = {"image_id": r["image_id"], "line": int(r["rank"]) + 1, "score_2d": float(r["score"]),
               "pixels": int(r["mask_pixels"])}
        for side in ("left", "right"):
            for src, dst in zip(box2d_columns(side), box2d_columns(f"roi_{side}")):
                row[dst] = float(r[src])
        out.setdefault(r["image_id"], []).append(row)
    for rows in out.values():
        rows.sort(key=lambda r: r["line"])
    return out


def detected_frames(predicted: Artifact, image_ids: Sequence[str], min_score: float
                    ) -> Iterator[tuple[str, tuple[str, str] | None, list[dict]]]:
    """Per frame of ``image_ids``, in order: ``(image_id, problem, rois)``. ``problem`` is the
    ``(status, reason)`` a detected-RoI stage gives a frame predict-2d did not detect (its own status,
    or ``not_detected`` where it has no row), else None; ``rois`` are :func:`detected_rois`' rows."""
    status = {r["image_id"]: r for r in predicted.rows("frames", filters=[("image_id", "in", list(image_ids))])}
    by_frame = detected_rois(predicted, image_ids, min_score)
    for image_id in image_ids:
        frame = status.get(image_id)
        if frame is None:
            yield image_id, ("not_detected", f"{predicted.ref} has no row for this frame"), []
        elif frame["status"] != "ok":
            yield image_id, (frame["status"], frame["reason"]), []
        else:
            yield image_id, None, by_frame.get(image_id, [])


def detected_masks(predicted: Artifact, image_id: str, rois: list[dict], shape: tuple[int, int]) -> np.ndarray:
    """The frame's mask PNG (detection ``line`` = rank + 1), or zeros of ``shape`` where the frame has
    no RoI to read it for."""
    return predicted.read("masks", image_id, read_png_uint16) if rois else np.zeros(shape, np.uint16)


_LOADED: dict[str, tuple] = {}


def _cached(trained: Artifact, loader) -> tuple:
    if trained.ref not in _LOADED:
        _LOADED.clear()
        _LOADED[trained.ref] = loader(trained)
    return _LOADED[trained.ref]


def cached_network(trained: Artifact) -> tuple[IDispNetConfig, IDispNet]:
    """:func:`load_network`, once per process (per-item stages call it for every chunk)."""
    return _cached(trained, load_network)


def cached_detector(trained: Artifact) -> tuple[StereoMaskRCNNConfig, StereoMaskRCNN]:
    """:func:`load_detector`, once per process."""
    return _cached(trained, load_detector)


def cached_box3d(trained: Artifact) -> tuple[Box3DConfig, Box3DNet]:
    """:func:`load_box3d`, once per process."""
    return _cached(trained, load_box3d)

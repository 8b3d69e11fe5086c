"""Image and field I/O at the edge of the library (SimpleITK), atomic output files and folders.

Images are read with SimpleITK, which keeps origin, spacing and direction in LPS. Arrays come back
in (k, j, i) order with an ``ImageGeometry`` beside them. Writers never overwrite their inputs and
write through a temporary file that is renamed at the end, so a half-written file never looks
complete.
"""

from __future__ import annotations

import glob
import logging
import os
import shutil
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import SimpleITK as sitk

from .geometry import ImageGeometry

log = logging.getLogger(__name__)
#: File in a temporary output folder naming the process that writes it ("HOST PID IDENTITY",
#: IDENTITY from ``process_identity`` or "-").
OWNER_FILE = ".lungfereg-owner"

IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")


class InputError(ValueError):
    """Bad user input: the message names the file or value and says how to fix it."""


def geometry_of(image: sitk.Image) -> ImageGeometry:
    if image.GetDimension() != 3:
        raise InputError(f"expected a 3-D image, got {image.GetDimension()}-D")
    return ImageGeometry(
        size=tuple(int(n) for n in image.GetSize()),
        spacing=tuple(float(s) for s in image.GetSpacing()),
        origin=tuple(float(o) for o in image.GetOrigin()),
        direction=tuple(float(d) for d in image.GetDirection()),
    )


def apply_geometry(image: sitk.Image, geometry: ImageGeometry) -> sitk.Image:
    image.SetSpacing(geometry.spacing)
    image.SetOrigin(geometry.origin)
    image.SetDirection(geometry.direction)
    return image


def array_to_image(array: np.ndarray, geometry: ImageGeometry, is_vector: bool | None = None) -> sitk.Image:
    """numpy array (k, j, i) or (k, j, i, c) -> SimpleITK image with the given LPS geometry."""
    array = np.asarray(array)
    if is_vector is None:
        is_vector = array.ndim == 4
    expected = geometry.array_shape
    if tuple(array.shape[:3]) != expected:
        raise ValueError(f"array shape {array.shape[:3]} does not match grid (k, j, i) {expected}")
    image = sitk.GetImageFromArray(array, isVector=is_vector)
    return apply_geometry(image, geometry)


def _check_image_path(path: Path) -> None:
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if not str(path).lower().endswith(IMAGE_SUFFIXES):
        raise InputError(f"{path}: not a supported image file (use one of {', '.join(IMAGE_SUFFIXES)})")


def read_image(path: str | os.PathLike) -> tuple[np.ndarray, ImageGeometry]:
    """Read a scalar or vector image. Returns (array (k, j, i[, c]), LPS geometry)."""
    path = Path(path)
    _check_image_path(path)
    try:
        image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise InputError(f"{path}: cannot be read as an image ({exc.args[0].splitlines()[0]})") from exc
    if image.GetDimension() != 3:
        raise InputError(f"{path}: expected a 3-D image, got {image.GetDimension()}-D")
    return sitk.GetArrayFromImage(image), geometry_of(image)


def _header_reader(path: Path) -> sitk.ImageFileReader:
    """A SimpleITK reader of ``path`` with its header read; InputError for a missing, unsupported
    or unreadable file."""
    _check_image_path(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        raise InputError(f"{path}: cannot be read as an image ({exc.args[0].splitlines()[0]})") from exc
    return reader


def read_image_box(path: str | os.PathLike, start_kji, stop_kji) -> np.ndarray:
    """A box of a scalar image file: ``array[k0:k1, j0:j1, i0:i1]`` of its (k, j, i) array, with
    start_kji = (k0, j0, i0) and stop_kji = (k1, j1, i1) (numpy order, stop exclusive, within the
    grid). Only that region is asked of the reader (SimpleITK's ``SetExtractIndex``), so formats
    that can stream (NRRD, MetaImage, plain NIfTI) read no more of the file, and the memory is
    the box's; compressed files are decompressed up to its end."""
    path = Path(path)
    reader = _header_reader(path)
    try:
        if reader.GetNumberOfComponents() != 1:  # checked first: a region of a vector NIfTI crashes SimpleITK 2.6
            raise InputError(f"{path}: expected a scalar image, this one has {reader.GetNumberOfComponents()} components")
        shape = tuple(reversed(reader.GetSize()))
        start, stop = [int(v) for v in start_kji], [int(v) for v in stop_kji]
        if len(shape) != 3 or not all(0 <= a < b <= n for a, b, n in zip(start, stop, shape)):
            raise InputError(f"{path}: the box {start}..{stop} (k, j, i) is not inside its grid {list(shape)}")
        reader.SetExtractIndex(start[::-1])  # SimpleITK order (i, j, k); a size 1 keeps the axis
        reader.SetExtractSize([b - a for a, b in zip(start, stop)][::-1])
        return sitk.GetArrayFromImage(reader.Execute())
    except RuntimeError as exc:
        raise InputError(f"{path}: cannot be read as an image ({exc.args[0].splitlines()[0]})") from exc


def read_mask(path: str | os.PathLike, label: int | None = None) -> tuple[np.ndarray, ImageGeometry]:
    """Read a label image as a boolean mask (k, j, i) with its LPS geometry: voxels equal to
    ``label``, or all non-zero voxels when ``label`` is None. InputError for a vector image, for
    non-integer values (a probability map or a CT in floats) and, without ``label``, for negative
    values (a CT in HU, whose every non-zero voxel would count as lung)."""
    array, geometry = read_image(path)
    if array.ndim != 3:
        raise InputError(f"{path}: a mask must be a scalar image, this one has {array.shape[-1]} components")
    if label is None and array.dtype.kind in "if" and array.min() < 0:
        raise InputError(f"{path}: holds negative values (down to {float(array.min()):g}), as a CT in HU does, so it "
                         "is not a mask; pass the lung mask, with the CT as --ct, or pick the lung's value with "
                         "the --*-label option")
    if not holds_integers(array):
        raise InputError(f"{path}: holds non-integer values ({float(array.min()):g} to {float(array.max()):g}), so it "
                         "is not a mask; threshold a probability map first (e.g. at 0.5), or pass the CT as --ct")
    mask = array != 0 if label is None else array == label
    if not mask.any():
        what = "no non-zero voxels" if label is None else f"no voxels with label {label}"
        raise InputError(f"{path}: mask is empty ({what}); check the file or the --*-label option")
    return mask, geometry


def holds_integers(values: np.ndarray) -> bool:
    """Whether an image holds only integer values: any integer dtype does, floats must be whole."""
    values = np.asarray(values)
    return values.dtype.kind in "iub" or (values.dtype.kind == "f" and bool(np.all(np.mod(values, 1) == 0)))


def read_label_image(path: str | os.PathLike) -> tuple[np.ndarray, ImageGeometry]:
    """Read a label image (k, j, i) with its geometry, in its own dtype; InputError when the file
    holds a vector image, non-integer values (a CT or a probability map, not labels) or labels
    beyond the int64 range."""
    array, geometry = read_image(path)
    if array.ndim != 3:
        raise InputError(f"{path}: a label image must be a scalar image, this one has {array.shape[-1]} components")
    if array.dtype.kind not in "iubf":
        raise InputError(f"{path}: pixel type {array.dtype} is not a label type; export an integer labelmap")
    if not holds_integers(array):
        raise InputError(f"{path}: holds non-integer values, so it is not a label image; export the "
                         "segmentation as a labelmap")
    if array.dtype == np.uint64 and array.max() > np.iinfo(np.int64).max:
        raise InputError(f"{path}: labels above {np.iinfo(np.int64).max} are not supported; renumber the labels")
    return array, geometry


def current_umask() -> int:
    """The process's file-mode creation mask (e.g. 0o022), for giving the files made by
    ``tempfile`` (created 0600, folders 0700, whatever the umask) the modes a plain ``open`` or
    ``mkdir`` would have. Read from /proc on Linux; elsewhere set and at once restored."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary file name beside ``path`` (same suffix, so writers pick the format) and
    move it onto ``path`` only when the block succeeds; on failure nothing is left behind. The
    file gets the mode the user's umask gives a new file (0644 under the usual 022)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: output folder does not exist; create it first")
    suffix = ".nii.gz" if path.name.lower().endswith(".nii.gz") else path.suffix
    fd, tmp = tempfile.mkstemp(suffix=suffix, dir=path.parent, prefix=".tmp_")
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 0600 would hide results from colleagues
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_image(path: str | os.PathLike, array: np.ndarray, geometry: ImageGeometry,
                is_vector: bool | None = None, compress: bool = True) -> Path:
    """Write an array (k, j, i[, c]) with LPS geometry. Atomic: temp file then rename."""
    image = array_to_image(array, geometry, is_vector)
    with atomic_file(path) as tmp:
        sitk.WriteImage(image, tmp, useCompression=compress)
    return Path(path)


def prepare_output_folder(out_dir: str | os.PathLike, overwrite: bool, inputs: list) -> Path:
    """Check that out_dir may be written (it holds none of the inputs; it is new or empty unless
    overwrite) and return a fresh temporary sibling folder to write the results into."""
    out_dir = Path(out_dir).resolve()
    for path in inputs:
        if path is not None and out_dir in (Path(path).resolve(), *Path(path).resolve().parents):
            raise InputError(f"{out_dir}: the output folder contains the input {path}; choose another --out")
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:
        raise InputError(f"{out_dir}: output folder exists and is not empty; choose another --out or pass --overwrite")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_abandoned_folders(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 0700 would survive the final rename
    (tmp / OWNER_FILE).write_text(f"{socket.gethostname()} {os.getpid()} {process_identity(os.getpid()) or '-'}\n")
    return tmp


def process_identity(pid: int) -> str | None:
    """Who process ``pid`` is, beyond its number, on Linux: "BOOT_ID/PID_NAMESPACE/START_TICKS"
    (the kernel's boot id, the pid namespace of this process, and the process's start time in
    clock ticks since boot, field 22 of /proc/PID/stat). A pid number alone can be reused after
    the process ends, and two containers can share a host name but not a process table; this
    tells those apart. None when there is no such process, when it cannot be read (hidepid), when
    /proc belongs to another pid namespace, or when there is no /proc (macOS, Windows)."""
    try:
        if os.readlink("/proc/self") != str(os.getpid()):
            return None  # a /proc mounted for another pid namespace
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        namespace = os.readlink("/proc/self/ns/pid")
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    start = stat[stat.rindex(")") + 2:].split()[19]  # after "pid (comm) ": field 3 is index 0
    return f"{boot}/{namespace.removeprefix('pid:').strip('[]')}/{start}"


def boot_time() -> float | None:
    """When this Linux machine booted (seconds since the epoch, ``btime`` of /proc/stat); None
    without /proc."""
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith("btime "):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def _process_is_gone(pid: int) -> bool:
    """True only when no process ``pid`` exists on this machine (POSIX). On Windows signal 0 would
    be a Ctrl+C event to the console, so nothing is ever declared gone there."""
    if os.name == "nt":
        return False
    try:
        os.kill(pid, 0)  # signal 0: existence check only
    except ProcessLookupError:
        return True
    except (PermissionError, OSError):
        return False  # exists (another user's), or cannot tell: keep the folder
    return False


#: A folder from another pid namespace (another container, e.g. this one before a restart) whose
#: files are all older than this (s) is abandoned: its pid cannot be checked from here, and a
#: running ``lungfereg run`` touches its owner file every ``OWNER_HEARTBEAT_S`` (``owner_heartbeat``).
FOREIGN_FOLDER_STALE_S = 24 * 3600.0
OWNER_HEARTBEAT_S = 600.0


def owner_heartbeat(folder: Path, interval_s: float | None = None) -> Callable[[], None]:
    """A function that touches ``folder``'s owner file when ``interval_s`` (default
    ``OWNER_HEARTBEAT_S``) has passed since the last touch (call it from a progress callback), so
    that a long run's folder never looks abandoned to ``remove_abandoned_folders`` in another
    container."""
    interval_s = OWNER_HEARTBEAT_S if interval_s is None else interval_s
    last = [time.monotonic()]

    def beat() -> None:
        now = time.monotonic()
        if now - last[0] >= interval_s:
            last[0] = now
            try:
                os.utime(folder / OWNER_FILE)
            except OSError:  # the folder is being removed; the run will notice when it writes
                pass

    return beat


def _owner_is_gone(owner: str, written: float) -> bool:
    """Whether the run named by an owner file's text ("HOST PID [IDENTITY]"), whose folder was
    last written at time ``written`` (the newest mtime in it, seconds since the epoch), has
    certainly ended.

    With a Linux identity (``process_identity``): on this boot, when its pid is gone or now
    belongs to a later process; from another boot, only when the folder is older than this boot
    (a newer one comes from another machine with this host name on a shared disk); from another
    pid namespace (another container, or this one before a restart), whose pid cannot be checked
    from here, only when the folder is older than ``FOREIGN_FOLDER_STALE_S``.
    Without one: when the pid is gone."""
    fields = owner.split()
    if len(fields) not in (2, 3):
        raise ValueError(f"not an owner record: {owner!r}")
    host, pid = fields[0], int(fields[1])
    if host != socket.gethostname():
        return False
    recorded = fields[2] if len(fields) == 3 and fields[2] != "-" else None
    ours = process_identity(os.getpid())
    if recorded is None or ours is None:
        return _process_is_gone(pid)
    (boot, namespace, _), (our_boot, our_namespace, _) = recorded.split("/"), ours.split("/")
    if boot != our_boot:
        booted = boot_time()
        return booted is not None and written < booted
    if namespace != our_namespace:
        return time.time() - written > FOREIGN_FOLDER_STALE_S
    current = process_identity(pid)
    return _process_is_gone(pid) if current is None else current != recorded


def remove_abandoned_folders(out_dir: Path) -> list[Path]:
    """Remove the hidden temporary siblings ``.NAME.partial-*`` of out_dir left by runs that were
    killed (SIGKILL, out of memory, power loss) before they could clean up: only those whose
    writing process, named in their owner file, has ended on this host (``_owner_is_gone``;
    POSIX, nothing is removed on Windows). Folders of live runs, of other hosts (a shared disk),
    of other containers (Linux; unless untouched for a day) or without an owner file are left
    alone, and so is a ``.NAME.old-*`` folder (complete earlier results, kept by a kill during the
    final renames).
    Without /proc (macOS), hosts that share a name but not a process table should not write into
    one output folder at once. Returns the folders removed."""
    removed = []
    for folder in sorted(out_dir.parent.glob(f".{glob.escape(out_dir.name)}.partial-*")):
        try:
            owner = (folder / OWNER_FILE).read_text()
            written = max(entry.stat().st_mtime for entry in (folder, *folder.iterdir()))
            abandoned = _owner_is_gone(owner, written)
        except (OSError, ValueError):
            continue
        if abandoned:
            log.info("removing %s, left by a run that has ended (%s)", folder, owner.strip())
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def commit_output_folder(tmp_dir: Path, out_dir: str | os.PathLike) -> Path:
    """Move a completed temporary folder into place (an old out_dir is replaced last, and put
    back should the move fail). The owner file goes once the new folder is in place."""
    out_dir = Path(out_dir).resolve()
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        out_dir.rename(old)
    try:
        Path(tmp_dir).rename(out_dir)
    except BaseException:
        if old is not None and not out_dir.exists():
            old.rename(out_dir)  # the earlier results stay where they were
        raise
    (out_dir / OWNER_FILE).unlink(missing_ok=True)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out_dir


def geometry_of_file(path: str | os.PathLike) -> ImageGeometry:
    """The LPS grid geometry of an image file, read from its header only."""
    path = Path(path)
    reader = _header_reader(path)
    if reader.GetDimension() != 3:
        raise InputError(f"{path}: expected a 3-D image, got {reader.GetDimension()}-D")
    return ImageGeometry(tuple(int(n) for n in reader.GetSize()), tuple(reader.GetSpacing()),
                         tuple(reader.GetOrigin()), tuple(reader.GetDirection()))

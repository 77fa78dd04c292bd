"""EGL device enumeration: which GPUs (and software rasterizers) a context can be created on.

``list_devices`` asks libEGL through ctypes (``EGL_EXT_device_enumeration``: ``eglQueryDevicesEXT``,
``eglQueryDeviceStringEXT``, ``eglQueryDeviceAttribEXT``, all found with ``eglGetProcAddress``)
for every device, its extensions, its DRM nodes and, on NVIDIA's driver, its CUDA device id. The
GL strings come from a real context on each device, created in a fresh interpreter
(``python -m parrender.render.devices INDEX``): a driver that crashes or hangs on one device then
costs that probe, not the listing, and no context or display is ever made in this process (EGL
contexts and fork do not mix). Enumeration itself does load the EGL vendor libraries here, so call
``list_devices`` only where the process will not ``fork`` without ``exec`` afterwards (the engine
spawns). The index is the one ``create_context(device_index=...)`` and a config's ``device`` key
take; it is not CUDA's order, hence the CUDA column.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass, field

EGL_EXTENSIONS = 0x3055
EGL_VENDOR = 0x3053
EGL_DRM_DEVICE_FILE_EXT = 0x3233
EGL_CUDA_DEVICE_NV = 0x323A
EGL_RENDERER_EXT = 0x335F
EGL_DRM_RENDER_NODE_FILE_EXT = 0x3377
EGL_TRUE = 1

PROBE_TIMEOUT_S = 60.0
"""Per-device limit of the GL probe: a first NVIDIA context can take seconds; a hung driver must
not hang the listing."""

SCHEMA = "parrender-devices"


class DeviceError(RuntimeError):
    """EGL devices cannot be listed here (no libEGL, no device enumeration, no device)."""


@dataclass
class EglDevice:
    """One EGL device as ``eglQueryDevicesEXT`` lists it, plus what a context on it reports."""

    index: int
    extensions: list[str] = field(default_factory=list)
    drm_device: str | None = None  # EGL_DRM_DEVICE_FILE_EXT, e.g. /dev/dri/card0
    drm_render_node: str | None = None  # EGL_DRM_RENDER_NODE_FILE_EXT, e.g. /dev/dri/renderD128
    cuda_device: int | None = None  # EGL_CUDA_DEVICE_NV (NVIDIA only)
    egl_vendor: str | None = None  # EGL_EXT_device_query_name, where the driver has it
    egl_renderer: str | None = None
    gl: dict | None = None  # context_info of a 4.3 core context on this device
    gl_error: str | None = None  # why no such context could be made
    software: bool = False

    @property
    def usable(self) -> bool:
        """Whether an OpenGL 4.3 core context was created on this device."""
        return self.gl is not None and self.gl_error is None

    def to_json(self) -> dict:
        """A JSON-friendly dict (``usable`` included)."""
        doc = asdict(self)
        doc["usable"] = self.usable
        return doc


@dataclass
class DeviceListing:
    """Every EGL device of this machine and the libEGL that listed them."""

    library: str
    client_extensions: list[str]
    devices: list[EglDevice]

    def to_json(self) -> dict:
        """The ``parrender devices --json`` document."""
        return {
            "schema": SCHEMA,
            "schema_version": 1,
            "egl_library": self.library,
            "client_extensions": self.client_extensions,
            "devices": [d.to_json() for d in self.devices],
        }


# -- EGL through ctypes ----------------------------------------------------------------------------
def _load_egl():
    """``(library, name)``: libEGL.so.1 (the glvnd dispatcher, which glcontext loads too)."""
    names = ["libEGL.so.1"]
    found = ctypes.util.find_library("EGL")
    if found and found not in names:
        names.append(found)
    errors = []
    for name in names:
        try:
            return ctypes.CDLL(name), name
        except OSError as exc:
            errors.append(str(exc))
    from parrender.render.context import INSTALL_HINT

    raise DeviceError(f"no EGL library (libEGL.so.1) could be loaded ({'; '.join(errors)}): {INSTALL_HINT}")


def _proc(egl, name: str, restype, *argtypes):
    """An EGL extension function from ``eglGetProcAddress``, or None where the driver lacks it."""
    address = egl.eglGetProcAddress(name.encode())
    if not address:
        return None
    return ctypes.CFUNCTYPE(restype, *argtypes)(address)


def query_egl_devices() -> DeviceListing:
    """List the EGL devices with their extensions, DRM nodes and CUDA ids (no GL context is made).

    Raises ``DeviceError`` with one line when libEGL is missing, lacks device enumeration, or
    lists no device.
    """
    egl, name = _load_egl()
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    egl.eglQueryString.restype = ctypes.c_char_p
    egl.eglQueryString.argtypes = [ctypes.c_void_p, ctypes.c_int]
    # EGL_NO_DISPLAY: client extensions (EGL 1.5 / EGL_EXT_client_extensions); NULL on old EGLs
    raw = egl.eglQueryString(None, EGL_EXTENSIONS)
    client = raw.decode(errors="replace").split() if raw else []
    query_devices = _proc(
        egl,
        "eglQueryDevicesEXT",
        ctypes.c_uint,
        ctypes.c_int,
        ctypes.POINTER(ctypes.c_void_p),
        ctypes.POINTER(ctypes.c_int),
    )
    if query_devices is None or not ({"EGL_EXT_device_enumeration", "EGL_EXT_device_base"} & set(client)):
        from parrender.render.context import INSTALL_HINT

        raise DeviceError(
            f"{name} offers no EGL_EXT_device_enumeration (eglQueryDevicesEXT), so no EGL driver "
            f"that lists devices is installed: {INSTALL_HINT}"
        )
    count = ctypes.c_int(0)
    if query_devices(0, None, ctypes.byref(count)) != EGL_TRUE:
        raise DeviceError(f"eglQueryDevicesEXT failed (EGL error 0x{_egl_error(egl):x})")
    if count.value <= 0:
        raise DeviceError(
            f"{name} lists no EGL devices: no GPU driver and no Mesa software device is installed"
        )
    handles = (ctypes.c_void_p * count.value)()
    if query_devices(count.value, handles, ctypes.byref(count)) != EGL_TRUE:
        raise DeviceError(f"eglQueryDevicesEXT failed (EGL error 0x{_egl_error(egl):x})")
    query_string = _proc(egl, "eglQueryDeviceStringEXT", ctypes.c_char_p, ctypes.c_void_p, ctypes.c_int)
    query_attrib = _proc(
        egl,
        "eglQueryDeviceAttribEXT",
        ctypes.c_uint,
        ctypes.c_void_p,
        ctypes.c_int,
        ctypes.POINTER(ctypes.c_ssize_t),
    )
    devices = []
    for index in range(count.value):
        handle = handles[index]

        def string(attribute: int, handle=handle) -> str | None:
            if query_string is None:
                return None
            value = query_string(handle, attribute)
            return value.decode(errors="replace") if value else None

        extensions = (string(EGL_EXTENSIONS) or "").split()
        device = EglDevice(index=index, extensions=extensions)
        # each string is queried only under its extension: asking anyway sets EGL_BAD_ATTRIBUTE,
        # and some drivers log it
        if "EGL_EXT_device_drm" in extensions:
            device.drm_device = string(EGL_DRM_DEVICE_FILE_EXT)
        if "EGL_EXT_device_drm_render_node" in extensions:
            device.drm_render_node = string(EGL_DRM_RENDER_NODE_FILE_EXT)
        if "EGL_EXT_device_query_name" in extensions:
            device.egl_vendor = string(EGL_VENDOR)
            device.egl_renderer = string(EGL_RENDERER_EXT)
        if "EGL_NV_device_cuda" in extensions and query_attrib is not None:
            value = ctypes.c_ssize_t(-1)
            if query_attrib(handle, EGL_CUDA_DEVICE_NV, ctypes.byref(value)) == EGL_TRUE:
                device.cuda_device = int(value.value)
        device.software = "EGL_MESA_device_software" in extensions
        devices.append(device)
    return DeviceListing(library=name, client_extensions=client, devices=devices)


def _egl_error(egl) -> int:
    egl.eglGetError.restype = ctypes.c_int
    return int(egl.eglGetError())


# -- GL probes -------------------------------------------------------------------------------------
def _probe_env() -> dict:
    env = dict(os.environ)
    from parrender.render.context import REQUIRE_GPU_ENV

    # the listing shows software devices too; --require-gpu is for rendering, not for looking
    env.pop(REQUIRE_GPU_ENV, None)
    return env


def probe_gl(indices, timeout_s: float = PROBE_TIMEOUT_S) -> dict[int, tuple[dict | None, str | None]]:
    """``{index: (context_info or None, error or None)}``: one fresh interpreter per device, run in parallel."""
    env = _probe_env()
    procs = {}
    for index in indices:
        procs[index] = subprocess.Popen(
            [sys.executable, "-m", "parrender.render.devices", str(index)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, env=env,
        )  # fmt: skip
    results = {}
    for index, proc in procs.items():
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            results[index] = (None, f"the GL probe did not finish in {timeout_s:g} s (driver hang?)")
            continue
        results[index] = _parse_probe(proc.returncode, out, err)
    return results


def _parse_probe(returncode: int, out: str, err: str) -> tuple[dict | None, str | None]:
    for line in reversed(out.splitlines()):
        if line.startswith("{"):
            try:
                doc = json.loads(line)
            except ValueError:
                break
            return doc.get("gl"), doc.get("error")
    # no answer: the driver crashed the probe (a signal) or printed garbage
    detail = " ".join(err.split())[-300:] or "no output"
    how = f"killed by signal {-returncode}" if returncode < 0 else f"exit status {returncode}"
    return None, f"the GL probe failed ({how}): {detail}"


def _probe_main(index: int) -> int:
    """Child side of ``probe_gl``: print one JSON line with the device's GL strings or the error."""
    from parrender.render.context import ContextError, context_info, create_context

    doc: dict = {"index": index, "gl": None, "error": None}
    try:
        ctx = create_context(device_index=index)
    except ContextError as exc:
        doc["error"] = str(exc)
        # no 4.3 core context: what does the device offer at all? (moderngl's own minimum, 3.3)
        try:
            import moderngl

            from parrender.render.context import _device_index_env

            with _device_index_env(index):
                ctx = moderngl.create_context(standalone=True, backend="egl", device_index=index)
            doc["gl"] = context_info(ctx)
            ctx.release()
        except Exception:  # noqa: BLE001, S110 - the first error already says why the device is unusable
            pass
    else:
        doc["gl"] = context_info(ctx)
        ctx.release()
    print(json.dumps(doc), flush=True)
    return 0


def list_devices(probe: bool = True, timeout_s: float = PROBE_TIMEOUT_S) -> DeviceListing:
    """Every EGL device, with GL vendor/renderer/version from a context on each when ``probe``.

    ``software`` is set from the GL renderer where a context was made (llvmpipe & co.), else
    from Mesa's ``EGL_MESA_device_software``. Raises ``DeviceError`` (one line) where EGL cannot
    list devices.
    """
    from parrender.render.context import is_software_renderer

    listing = query_egl_devices()
    if probe:
        results = probe_gl([d.index for d in listing.devices], timeout_s)
        for device in listing.devices:
            device.gl, device.gl_error = results[device.index]
            if device.gl is not None:
                device.software = device.software or is_software_renderer(device.gl.get("renderer", ""))
    return listing


# -- output ----------------------------------------------------------------------------------------
def format_listing(listing: DeviceListing) -> str:
    """The readable table of ``parrender devices``: one row a device, then its details."""
    n = len(listing.devices)
    lines = [f"{n} EGL device{'' if n == 1 else 's'} ({listing.library}); the index is a config's device key"]
    rows = [("index", "type", "GL renderer", "GL version", "DRM node", "render node", "CUDA")]
    for d in listing.devices:
        kind = "software" if d.software else ("GPU" if d.usable else "?")
        if d.gl_error is not None:
            kind += " (unusable)"
        renderer = (d.gl or {}).get("renderer") or d.egl_renderer or "-"
        version = (d.gl or {}).get("version") or "-"
        cuda = "-" if d.cuda_device is None else str(d.cuda_device)
        rows.append(
            (str(d.index), kind, renderer, version, d.drm_device or "-", d.drm_render_node or "-", cuda)
        )
    widths = [max(len(row[c]) for row in rows) for c in range(len(rows[0]))]
    for row in rows:
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    for d in listing.devices:
        lines.append("")
        vendor = (d.gl or {}).get("vendor") or d.egl_vendor
        if vendor:
            lines.append(f"device {d.index}: GL vendor {vendor}")
        lines.append(f"device {d.index}: extensions {' '.join(d.extensions) or '-'}")
        if d.gl_error is not None:
            lines.append(f"device {d.index}: no OpenGL 4.3 context: {d.gl_error}")
    return "\n".join(lines)


if __name__ == "__main__":  # the probe child of probe_gl
    sys.exit(_probe_main(int(sys.argv[1])))

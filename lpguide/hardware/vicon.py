"""Vicon tracker: the three probe-cuff markers (and a patient reference's) through the Vicon
DataStream SDK.

The SDK's Python bindings (``vicon_dssdk``, shipped with the Vicon DataStream SDK, not on PyPI)
are imported only when a :class:`ViconPoseSource` is made, so the package imports and its tests
run without them; the simulator and dataset replay sources never need them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np

from lpguide.errors import LpguideError, MissingDependencyError
from lpguide.hardware.types import TrackerSample

__all__ = ["ViconPoseSource", "load_vicon_sdk"]


def load_vicon_sdk() -> ModuleType:
    """Import ``vicon_dssdk.ViconDataStream``.

    Raises
    ------
    MissingDependencyError
        The bindings are not installed (one line saying what to install).
    """
    try:
        from vicon_dssdk import ViconDataStream
    except ImportError:
        raise MissingDependencyError(
            "the Vicon DataStream SDK Python bindings (vicon_dssdk) are not installed: install "
            "them from the Vicon DataStream SDK (pip install <SDK folder>/Python/vicon_dssdk); "
            "the simulator and dataset replay sources work without them"
        ) from None
    return ViconDataStream


class ViconPoseSource:
    """Pose source reading labelled markers of one Vicon subject (the probe cuff).

    Parameters
    ----------
    host : str
        DataStream server, ``"host:port"`` (Vicon Tracker/Nexus serve on port 801).
    subject : str
        Name of the subject (the cuff's object in Vicon Tracker).
    markers : sequence of str
        Marker names, in the order of markers 1, 2, 3 of the centroid frame.
    reference_subject, reference_markers : str, sequence of str, optional
        A patient reference (:mod:`lpguide.integrity.reference`): its subject in Vicon Tracker
        and its three marker names, reported after the cuff's (``describe()["reference_markers"]``
        names them, the recorder writes them into ``session.json``). Default: none.
    sdk_module : module, optional
        Object providing ``Client`` (and optionally ``DataStreamException``) like
        ``vicon_dssdk.ViconDataStream``; default imports the real SDK (tests inject a fake).
    poll_timeout_s : float
        How long :meth:`read` waits for a new tracker frame, seconds.

    Raises
    ------
    MissingDependencyError
        ``vicon_dssdk`` is not installed.
    LpguideError
        The server cannot be reached (one line naming the host).

    Notes
    -----
    Each sample's ``timestamp_s`` is ``time.monotonic()`` when ``GetFrame`` returned minus the
    SDK's ``GetLatencyTotal()`` (s), i.e. the capture time on the host's clock, the same clock
    as :class:`~lpguide.hardware.uvc.UVCFrameSource`. Repeated frame numbers (the client pulled
    faster than the cameras run) are skipped. Positions are ``world`` (Vicon) coordinates, mm;
    an occluded marker gives a NaN row and ``occluded`` True.
    """

    def __init__(
        self,
        host: str = "localhost:801",
        subject: str = "Probe",
        markers: Sequence[str] = ("P1", "P2", "P3"),
        *,
        sdk_module: Any = None,
        poll_timeout_s: float = 2.0,
        reference_subject: str | None = None,
        reference_markers: Sequence[str] = (),
    ):
        self.host = str(host)
        self.subject = str(subject)
        self.marker_names = tuple(str(m) for m in markers)
        if not self.marker_names:
            raise LpguideError("Vicon source: no marker names given")
        self.reference_subject = None if reference_subject is None else str(reference_subject)
        self.reference_markers = tuple(str(m) for m in reference_markers)
        if (self.reference_subject is None) != (not self.reference_markers) or (
                self.reference_markers and len(self.reference_markers) != 3):
            raise LpguideError("Vicon source: a patient reference needs its subject and its 3 marker names")
        # (subject, marker) read for each reported marker: the cuff's, then the reference's
        self._read_list = [(self.subject, m) for m in self.marker_names] + [
            (self.reference_subject, m) for m in self.reference_markers]
        if set(self.marker_names) & set(self.reference_markers):
            raise LpguideError("Vicon source: the reference's marker names must differ from the cuff's")
        self.marker_names = self.marker_names + self.reference_markers
        self._poll_timeout_s = float(poll_timeout_s)
        sdk = load_vicon_sdk() if sdk_module is None else sdk_module
        self._client = None
        self._closed = False
        self._last_frame_number: int | None = None
        self._last_time_s = -np.inf
        self._n_delivered = 0
        self._n_repeated = 0
        try:
            client = sdk.Client()
            client.Connect(self.host)
            connected = bool(client.IsConnected()) if hasattr(client, "IsConnected") else True
        except Exception as err:  # DataStreamException or a socket error
            raise LpguideError(
                f"Vicon DataStream server {self.host}: cannot connect ({_one_line(err)})"
            ) from None
        if not connected:
            raise LpguideError(f"Vicon DataStream server {self.host}: cannot connect")
        self._client = client
        try:
            client.EnableMarkerData()
        except Exception as err:
            self.close()
            raise LpguideError(
                f"Vicon DataStream server {self.host}: cannot enable marker data ({_one_line(err)})"
            ) from None

    def read(self) -> TrackerSample:
        """Wait for the next tracker frame (a new frame number) and return its markers.

        Returns
        -------
        TrackerSample
            ``positions_mm`` (M, 3) in ``world`` mm, NaN rows where ``occluded``.

        Raises
        ------
        LpguideError
            No new frame within ``poll_timeout_s``, the subject or a marker is unknown to the
            server, or the source is closed.
        """
        if self._closed or self._client is None:
            raise LpguideError(f"Vicon DataStream server {self.host}: read after close")
        client = self._client
        deadline = time.monotonic() + self._poll_timeout_s
        last_problem = "no frame"
        while True:
            try:
                client.GetFrame()
                t_recv = time.monotonic()
                frame_number = int(client.GetFrameNumber())
            except Exception as err:  # no frame yet (the SDK raises), keep polling
                last_problem = _one_line(err)
                frame_number = None
                t_recv = time.monotonic()
            if frame_number is not None:
                if self._last_frame_number is None or frame_number > self._last_frame_number:
                    break
                self._n_repeated += 1
                last_problem = f"frame number stuck at {frame_number}"
            if t_recv > deadline:
                raise LpguideError(
                    f"Vicon DataStream server {self.host}: no new frame within "
                    f"{self._poll_timeout_s:g} s ({last_problem})"
                )
            time.sleep(0.0005)

        try:
            latency_s = float(client.GetLatencyTotal())
        except Exception:
            latency_s = 0.0
        if not np.isfinite(latency_s) or latency_s < 0:
            latency_s = 0.0
        m = len(self.marker_names)
        positions = np.full((m, 3), np.nan)
        occluded = np.ones(m, dtype=bool)
        for i, (subject, name) in enumerate(self._read_list):
            try:
                xyz, occ = client.GetMarkerGlobalTranslation(subject, name)
            except Exception as err:
                raise LpguideError(
                    f"Vicon subject {subject!r} marker {name!r}: cannot read "
                    f"({_one_line(err)}; is the subject enabled in Vicon Tracker?)"
                ) from None
            p = np.asarray(xyz, dtype=float).reshape(3)
            if not occ and np.all(np.isfinite(p)):
                positions[i] = p
                occluded[i] = False
        t = max(t_recv - latency_s, self._last_time_s)  # latency jitter must not reorder samples
        self._last_time_s = t
        self._last_frame_number = frame_number
        self._n_delivered += 1
        return TrackerSample(
            frame_number=frame_number,
            timestamp_s=float(t),
            marker_names=self.marker_names,
            positions_mm=positions,
            occluded=occluded,
        )

    def describe(self) -> dict:
        """JSON-ready settings: ``kind`` ("vicon"), ``host``, ``subject``, ``marker_names``,
        ``rate_hz`` (the server's frame rate, Hz, or None), ``samples_delivered``,
        ``repeated_frames_skipped``."""
        rate = None
        if self._client is not None and not self._closed:
            try:
                rate = float(self._client.GetFrameRate())
            except Exception:
                rate = None
        return {
            "kind": "vicon",
            "host": self.host,
            "subject": self.subject,
            "marker_names": list(self.marker_names),
            **({"reference_subject": self.reference_subject, "reference_markers": list(self.reference_markers)}
               if self.reference_markers else {}),
            "rate_hz": rate,
            "samples_delivered": self._n_delivered,
            "repeated_frames_skipped": self._n_repeated,
        }

    def close(self) -> None:
        """Disconnect from the server; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._client is not None:
            try:
                self._client.Disconnect()
            except Exception:
                pass

    def __enter__(self) -> ViconPoseSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text or type(err).__name__

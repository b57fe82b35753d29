"""What ``lpguide live`` prints at its end: the session in a few lines."""

from __future__ import annotations

__all__ = ["format_live_summary"]


def _lat(d: dict) -> str:
    if not d or not d.get("n"):
        return "none"
    return f"p50 {d['p50']:.1f}, p95 {d['p95']:.1f}, max {d['max']:.1f} ms (n {d['n']})"


def format_live_summary(s: dict) -> str:
    """The live loop's summary (:func:`lpguide.live.run.run_live`) as text."""
    lines = [f"live session: {s['stopped_by']} after {s['wall_s']:.1f} s; final state {s['final_state']}"
             + (f" ({s['final_reason']})" if s.get("final_reason") else "")]
    lines.append(f"  frames: {s['n_processed']} processed of {s['n_delivered']} delivered "
                 f"({s['n_dropped_newer_frame']} replaced by a newer one, {s['n_skipped_stale']} skipped "
                 f"as older than {s['max_age_ms']:g} ms, {s['n_bad_frames']} bad); "
                 f"{s['throughput_fps']} frames/s")
    lines.append(f"  latency capture -> published: {_lat(s['latency_ms'])}; pipeline {_lat(s['pipeline_ms'])}; "
                 f"oldest frame processed {s['oldest_processed_ms']:.1f} ms")
    r = s.get("registration")
    if r:
        lines.append(f"  registration: fitness {r['fitness']:.3f}, RMSE {r['inlier_rmse_mm']:.2f} mm, "
                     f"{r['n_cloud_points']} points from {r['n_frames_registration']} sweep frames, "
                     f"landmarks {', '.join(r['landmarks_captured']) or 'none'} ({r['seconds']:.1f} s)")
    counts = s.get("states") or {}
    if counts:
        lines.append("  frames by state: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    for t, p in (s.get("problems") or [])[:8]:
        lines.append(f"  at {t:.1f} s: {p}")
    if s.get("igtl"):
        lines.append(f"  OpenIGTLink: port {s['igtl']['port']}, {s['igtl']['frames_published']} frames published")
    return "\n".join(lines)

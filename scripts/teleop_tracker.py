#!/usr/bin/env python3
"""Hand tracker for `tacsushi-executor teleop`: MediaPipe Hand Landmarker on a
webcam or a video file, streaming landmark frames (version 1, one JSON object
per line; the format is documented in executor/src/teleop/landmarks.rs):

    {"v":1,"t":12.345,"hand":"right","score":0.97,"points":[[x,y,z], ... 21 points]}

to the executor over UDP (default udp://127.0.0.1:5005, what `teleop` listens
on by default) or to stdout (`--send -`, for `teleop --landmarks -`), and
optionally to a file (`--out FILE`, replayable with `teleop --landmarks FILE`).

This script is the one place with a camera-specific dependency. Optional
install, into the project's venv:

    .venv/bin/pip install mediapipe opencv-python
    mkdir -p .cache/mediapipe
    curl -L -o .cache/mediapipe/hand_landmarker.task \\
      https://storage.googleapis.com/mediapipe-models/hand_landmarker/hand_landmarker/float16/latest/hand_landmarker.task

Examples:

    .venv/bin/python scripts/teleop_tracker.py --camera 0            # webcam 0 -> udp://127.0.0.1:5005
    .venv/bin/python scripts/teleop_tracker.py --video demo.mp4 --out demo.jsonl --send -  > /dev/null
    .venv/bin/python scripts/teleop_tracker.py --video demo.mp4 --send - | \\
        target/release/tacsushi-executor teleop --hand sim --landmarks - --record ep.mcap

Coordinates: MediaPipe's world landmarks (metres, origin at the hand's centre)
by default; `--coords image` sends the normalized image landmarks instead.
The executor derives only angles, so either works.

Handedness: MediaPipe labels hands assuming a mirrored (selfie) image. An
operator-view camera is usually not mirrored, so the label is swapped by
default; pass `--mirrored` when the frames are already mirrored.

Timestamps `t`: seconds on this process's monotonic clock at capture (webcam),
or the frame's time in the video plus the start time (video file, paced at
the video's frame rate unless --no-pace).
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time

PROTOCOL_VERSION = 1
LANDMARKS = 21
DEFAULT_MODEL = ".cache/mediapipe/hand_landmarker.task"


def corrected_hand(label: str, mirrored: bool) -> str:
    """The operator's hand ("left"/"right") from MediaPipe's label, which
    assumes a mirrored image."""
    label = label.strip().lower()
    if label not in ("left", "right"):
        raise ValueError(f"unknown handedness label {label!r}")
    if mirrored:
        return label
    return "left" if label == "right" else "right"


def frame_line(t: float, hand: str, score: float, points) -> str:
    """One line of the landmark stream (no newline). `points`: 21 (x, y, z)."""
    pts = [[round(float(x), 5), round(float(y), 5), round(float(z), 5)] for (x, y, z) in points]
    if len(pts) != LANDMARKS:
        raise ValueError(f"{len(pts)} landmarks, a frame has {LANDMARKS}")
    score = min(max(float(score), 0.0), 1.0)
    return json.dumps(
        {"v": PROTOCOL_VERSION, "t": round(float(t), 6), "hand": hand, "score": round(score, 4), "points": pts},
        separators=(",", ":"),
    )


class Sink:
    """Where lines go: UDP datagrams, stdout, and optionally a file."""

    def __init__(self, send: str, out: str | None):
        self.udp = None
        self.stdout = send == "-"
        if send.startswith("udp://"):
            host, _, port = send[len("udp://") :].rpartition(":")
            if not host or not port.isdigit():
                raise SystemExit(f"--send {send!r}: expected udp://HOST:PORT or -")
            self.addr = (host, int(port))
            self.udp = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        elif not self.stdout:
            raise SystemExit(f"--send {send!r}: expected udp://HOST:PORT or -")
        self.file = open(out, "w", encoding="utf-8") if out else None
        self.sent = 0

    def send(self, line: str) -> None:
        if self.udp is not None:
            try:
                self.udp.sendto((line + "\n").encode(), self.addr)
            except OSError as e:  # nobody listening yet: keep tracking
                print(f"teleop_tracker: send to {self.addr}: {e}", file=sys.stderr)
        if self.stdout:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()
        if self.file is not None:
            self.file.write(line + "\n")
        self.sent += 1

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def self_check() -> int:
    """Prints one frame of a fixed hand with MediaPipe's (mirrored) label
    "Left": the executor's tests parse it (the wire format stays in sync)."""
    points = [(0.001 * i, 0.002 * i, -0.0005 * i) for i in range(LANDMARKS)]
    print(frame_line(1.5, corrected_hand("Left", mirrored=False), 0.93, points))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--camera", type=int, help="webcam index (OpenCV)")
    src.add_argument("--video", help="video file")
    src.add_argument("--self-check", action="store_true", help="print one frame of a fixed hand and exit (no MediaPipe needed)")
    ap.add_argument("--model", default=DEFAULT_MODEL, help=f"MediaPipe hand_landmarker.task (default {DEFAULT_MODEL})")
    ap.add_argument("--send", default="udp://127.0.0.1:5005", help="udp://HOST:PORT or - for stdout (default udp://127.0.0.1:5005)")
    ap.add_argument("--out", help="also write every line to this JSON-lines file")
    ap.add_argument("--coords", choices=["world", "image"], default="world", help="world landmarks (metres) or normalized image ones")
    ap.add_argument("--mirrored", action="store_true", help="the frames are already mirrored (selfie view): keep MediaPipe's label")
    ap.add_argument("--hand", choices=["right", "left", "any"], default="any", help="send only this hand (the executor also filters)")
    ap.add_argument("--num-hands", type=int, default=2, help="hands MediaPipe looks for")
    ap.add_argument("--min-confidence", type=float, default=0.5, help="MediaPipe's detection/presence/tracking confidence")
    ap.add_argument("--no-pace", action="store_true", help="video: do not wait for each frame's time (for --out)")
    ap.add_argument("--max-frames", type=int, default=0, help="stop after this many video frames (0: all)")
    args = ap.parse_args()
    if args.self_check:
        return self_check()
    if args.camera is None and args.video is None:
        ap.error("give --camera INDEX or --video FILE")

    try:
        import cv2
        import mediapipe as mp
        from mediapipe.tasks.python import BaseOptions
        from mediapipe.tasks.python import vision
    except ImportError as e:
        print(
            f"teleop_tracker: {e}. Install the optional tracker dependencies: .venv/bin/pip install mediapipe opencv-python",
            file=sys.stderr,
        )
        return 2
    try:
        with open(args.model, "rb"):
            pass
    except OSError as e:
        print(
            f"teleop_tracker: --model {args.model}: {e.strerror}. Download it:\n"
            "  mkdir -p .cache/mediapipe && curl -L -o .cache/mediapipe/hand_landmarker.task "
            "https://storage.googleapis.com/mediapipe-models/hand_landmarker/hand_landmarker/float16/latest/hand_landmarker.task",
            file=sys.stderr,
        )
        return 2

    options = vision.HandLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=args.model),
        running_mode=vision.RunningMode.VIDEO,
        num_hands=args.num_hands,
        min_hand_detection_confidence=args.min_confidence,
        min_hand_presence_confidence=args.min_confidence,
        min_tracking_confidence=args.min_confidence,
    )
    cap = cv2.VideoCapture(args.camera if args.camera is not None else args.video)
    if not cap.isOpened():
        what = f"--camera {args.camera}" if args.camera is not None else f"--video {args.video}"
        print(f"teleop_tracker: {what}: cannot open", file=sys.stderr)
        return 2
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    sink = Sink(args.send, args.out)
    start = time.monotonic()
    frames = detected = 0
    last_ms = -1
    try:
        with vision.HandLandmarker.create_from_options(options) as landmarker:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if args.video is not None:
                    t = start + frames / fps
                    if not args.no_pace:
                        time.sleep(max(0.0, t - time.monotonic()))
                else:
                    t = time.monotonic()
                frames += 1
                # VIDEO mode wants strictly increasing integer milliseconds.
                ms = max(int(round((t - start) * 1000.0)), last_ms + 1)
                last_ms = ms
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                result = landmarker.detect_for_video(mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb), ms)
                hands = result.hand_world_landmarks if args.coords == "world" else result.hand_landmarks
                for k, marks in enumerate(hands):
                    category = result.handedness[k][0]
                    hand = corrected_hand(category.category_name, args.mirrored)
                    if args.hand != "any" and hand != args.hand:
                        continue
                    sink.send(frame_line(t, hand, category.score, [(p.x, p.y, p.z) for p in marks]))
                    detected += 1
                if args.max_frames and frames >= args.max_frames:
                    break
    except KeyboardInterrupt:
        pass
    finally:
        cap.release()
        sink.close()
    print(f"teleop_tracker: {frames} frames, {detected} hands sent", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

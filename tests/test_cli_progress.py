"""The command line's pieces that need no Blender: frame ranges and their limit, the progress it
prints (lines on a pipe, a bar on a terminal), and how a farm splits frames into chunks."""

from __future__ import annotations

import io

import pytest

from addon import cli, farm


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_frame_ranges_and_their_limit():
    assert cli.parse_frames("3-5") == (3, 5) and cli.parse_frames("7") == (7, 7)
    cli.check_frame_count(1, cli.MAX_FRAMES, cli.MAX_FRAMES)
    with pytest.raises(cli.CommandLineError, match=r"1,000,001 frames, more than --max-frames 10,000; pass --max-frames 1000001"):
        cli.check_frame_count(0, 1_000_000, cli.MAX_FRAMES)


def test_progress_is_lines_on_a_pipe_and_a_bar_on_a_terminal():
    pipe = io.StringIO()
    shown = cli.FrameProgress(pipe, 2)
    shown.progress("frame 1", 0.25)  # the engine's progress: nothing on a pipe
    shown.frame({"frame": 1, "action": "baked", "seconds": 1.5, "reused_stages": []}, 1)
    shown.frame({"frame": 2, "action": "baked", "seconds": 0.1, "reused_stages": ["volume"]}, 2)
    assert pipe.getvalue().splitlines() == ["frame 1 (1/2): baked in 1.50 s",
                                            "frame 2 (2/2): reused from the stage cache (the same inputs were baked before) in 0.10 s"]
    terminal = Terminal()
    shown = cli.FrameProgress(terminal, 2)
    shown.progress("frame 1", 0.5)
    assert "[###############...............]  50% frame 1" in terminal.getvalue()
    shown.frame({"frame": 1, "action": "reused", "from_frame": 0, "seconds": 0.0}, 1)
    assert terminal.getvalue().endswith("\r\033[Kframe 1 (1/2): reused frame 0 (its files linked)\n")  # the bar is cleared first


def test_chunks_cover_every_frame_once_in_order():
    frames = list(range(1, 241))
    chunks = farm.chunks_of(frames, workers=4)
    assert chunks[0] == (1, 10) and len(chunks) == 24  # 240 / (4 tasks x 4 workers) = 15 -> at most 10
    assert [f for a, b in chunks for f in range(a, b + 1)] == frames
    assert farm.chunks_of([5, 6, 7], workers=8) == [(5, 5), (6, 6), (7, 7)]
    assert farm.chunks_of(frames[:7], workers=1, chunk=3) == [(1, 3), (4, 6), (7, 7)]

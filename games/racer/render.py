"""The racer's frames: the circuit drawn once per process, and a top-down camera that follows one
car (north up, looking ahead along its velocity, no text).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pygame

from games.racer.dynamics import CAR_LENGTH_M, CAR_WIDTH_M, OBSTACLE_COUNT, Cars
from games.racer.track import HALF_WIDTH_M, SAMPLE_SPACING_M, load_track

FRAME_WIDTH = 320
FRAME_HEIGHT = 240
PIXELS_PER_M = 3.0
CAMERA_LOOK_AHEAD_S = 0.6

TRACK_COLOURS = {
    "grass": (58, 122, 52),
    "asphalt": (92, 92, 98),
    "kerb_red": (196, 48, 40),
    "kerb_white": (236, 236, 236),
    "line": (228, 228, 228),
    "chequer": (20, 20, 20),
    "car": (214, 40, 40),
    "car_glass": (40, 40, 56),
    "obstacle": (44, 96, 200),
}


@functools.cache
def _background() -> pygame.Surface:
    """The whole circuit drawn once per process at PIXELS_PER_M."""
    track = load_track()
    width, height = np.ceil(track.world_size * PIXELS_PER_M).astype(int)
    surface = pygame.Surface((int(width), int(height)))
    surface.fill(TRACK_COLOURS["grass"])
    points = (track.centre - track.world_min) * PIXELS_PER_M
    kerb_stripe_m = 4.0
    for index, (px, py) in enumerate(points):
        stripe = int(index * SAMPLE_SPACING_M / kerb_stripe_m) % 2
        colour = TRACK_COLOURS["kerb_red"] if stripe else TRACK_COLOURS["kerb_white"]
        pygame.draw.circle(surface, colour, (px, py), HALF_WIDTH_M * PIXELS_PER_M)
    for px, py in points:
        pygame.draw.circle(
            surface, TRACK_COLOURS["asphalt"], (px, py), (HALF_WIDTH_M - 0.7) * PIXELS_PER_M
        )
    dash_m, gap_m = 3.0, 5.0
    for index in range(track.samples):
        if (index * SAMPLE_SPACING_M) % (dash_m + gap_m) < dash_m:
            following = points[(index + 1) % track.samples]
            pygame.draw.line(surface, TRACK_COLOURS["line"], points[index], following, 2)
    # A chequered start line across the track at arc length 0.
    squares = 8
    square_m = 2 * HALF_WIDTH_M / squares
    for row in range(2):
        for column in range(squares):
            lateral = -HALF_WIDTH_M + (column + 0.5) * square_m
            along = (row - 0.5) * square_m
            centre = track.centre[0] + lateral * track.normal[0] + along * track.tangent[0]
            colour = TRACK_COLOURS["line"] if (row + column) % 2 else TRACK_COLOURS["chequer"]
            _draw_box(
                surface,
                (centre - track.world_min) * PIXELS_PER_M,
                track.heading[0],
                square_m,
                square_m,
                colour,
            )
    return surface


def _draw_box(
    surface: pygame.Surface,
    centre_px: np.ndarray,
    heading: float,
    length_m: float,
    width_m: float,
    colour: tuple[int, int, int],
) -> None:
    forward = np.array([math.cos(heading), math.sin(heading)]) * (length_m / 2 * PIXELS_PER_M)
    side = np.array([-math.sin(heading), math.cos(heading)]) * (width_m / 2 * PIXELS_PER_M)
    corners = [
        centre_px + forward + side,
        centre_px + forward - side,
        centre_px - forward - side,
        centre_px - forward + side,
    ]
    pygame.draw.polygon(surface, colour, [tuple(corner) for corner in corners])


class Renderer:
    """Draws one car's view: the pre-drawn circuit under a camera that follows the car."""

    def __init__(self) -> None:
        self._background = _background()
        self._frame = pygame.Surface((FRAME_WIDTH, FRAME_HEIGHT))

    def draw(self, cars: Cars, car: int) -> np.ndarray:
        track = cars.track
        look_x = cars.x[car] + cars.velocity_x[car] * CAMERA_LOOK_AHEAD_S
        look_y = cars.y[car] + cars.velocity_y[car] * CAMERA_LOOK_AHEAD_S
        left = int(round((look_x - track.world_min[0]) * PIXELS_PER_M)) - FRAME_WIDTH // 2
        top = int(round((look_y - track.world_min[1]) * PIXELS_PER_M)) - FRAME_HEIGHT // 2
        left = min(max(left, 0), self._background.get_width() - FRAME_WIDTH)
        top = min(max(top, 0), self._background.get_height() - FRAME_HEIGHT)
        self._frame.blit(
            self._background, (0, 0), pygame.Rect(left, top, FRAME_WIDTH, FRAME_HEIGHT)
        )
        origin = track.world_min * PIXELS_PER_M + np.array([left, top])
        for obstacle in range(OBSTACLE_COUNT):
            position = np.array([cars.obstacle_x[car, obstacle], cars.obstacle_y[car, obstacle]])
            self._draw_car(
                position * PIXELS_PER_M - origin,
                float(cars.obstacle_heading[car, obstacle]),
                TRACK_COLOURS["obstacle"],
            )
        position = np.array([cars.x[car], cars.y[car]])
        self._draw_car(
            position * PIXELS_PER_M - origin, float(cars.heading[car]), TRACK_COLOURS["car"]
        )
        pixels = pygame.image.tobytes(self._frame, "RGB")
        return np.frombuffer(pixels, np.uint8).reshape(FRAME_HEIGHT, FRAME_WIDTH, 3).copy()

    def _draw_car(
        self, centre_px: np.ndarray, heading: float, colour: tuple[int, int, int]
    ) -> None:
        # A dark rim keeps a car legible on any background, in a small JPEG too.
        rim_m = 2 / PIXELS_PER_M
        _draw_box(
            self._frame,
            centre_px,
            heading,
            CAR_LENGTH_M + rim_m,
            CAR_WIDTH_M + rim_m,
            TRACK_COLOURS["car_glass"],
        )
        _draw_box(self._frame, centre_px, heading, CAR_LENGTH_M, CAR_WIDTH_M, colour)
        windscreen = centre_px + 0.45 * CAR_LENGTH_M / 2 * PIXELS_PER_M * np.array(
            [math.cos(heading), math.sin(heading)]
        )
        _draw_box(
            self._frame, windscreen, heading, 0.8, CAR_WIDTH_M * 0.8, TRACK_COLOURS["car_glass"]
        )

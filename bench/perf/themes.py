"""How well the comment themes recover planted themes, over match thresholds.

    python -m bench.perf.themes [--game apple|racer] [--thresholds 0.2 0.25 0.3 0.35 0.4]

The planted comments are Apple comments written for known themes, each worded many ways:
four behaviours (reaction time, the path's straightness, changes of direction, standing still),
comments that name no behaviour, and comments on the score, which no behaviour statistic
describes (they should form a cluster of their own). `agents.themes.theme_comments` groups them
at each threshold; printed per threshold: the adjusted Rand index against the planted themes,
the share of behaviour comments under their behaviour's theme, the share of no-behaviour
comments in the `none` group, and how many went to clusters. The tests' planted comments
(tests/app/study/test_themes.py) are another set, worded apart from these. `--game racer` groups a
smaller set of racer comments (five behaviours and verdicts, written once, not tuned on).
"""

from __future__ import annotations

import argparse
import time

PLANTED: dict[str, list[str]] = {
    "reaction_s": [
        "it went for the new apple the instant it showed up",
        "zero delay after the apple spawned, too fast for a person",
        "there was a short pause before it moved to the apple, like a human noticing",
        "reaction speed was inhumanly quick",
        "it took a moment to respond when the fruit appeared",
        "responded immediately every time a target popped up",
        "a moderate reaction span when the apple spawns",
        "slow to notice the new apple",
    ],
    "path_efficiency": [
        "took the most direct route every time",
        "the path was perfectly straight to the target",
        "it wandered around before getting to the apple",
        "meandering curvy route, not efficient",
        "went in a beeline to each apple",
        "it took detours instead of the shortest way",
        "optimal path, no wasted movement",
        "zigzagged its way over rather than going straight",
    ],
    "action_changes_per_s": [
        "the movement was jittery and twitchy",
        "it kept flicking back and forth between directions",
        "constant tiny corrections, very shaky",
        "changed direction far too often",
        "erratic movements, switching keys all the time",
        "the controls were smooth, few changes of direction",
        "it vibrated in place, rapid direction changes",
        "frantic key presses",
    ],
    "idle_share": [
        "it stood still for long stretches",
        "it paused a lot and did nothing",
        "never stopped moving, not even for a second",
        "sometimes it just waited without moving",
        "there were idle moments where it froze",
        "it hesitated and stayed put",
    ],
    "none": [
        "looks natural",
        "no idea",
        "just a guess",
        "felt like a real person playing",
        "I can't tell",
        "seemed robotic",
        "definitely a bot",
        "not sure at all",
    ],
    "score": [
        "it collected a lot of apples, a very high score",
        "scored many points quickly",
        "its score was really low, it missed apples",
        "got lots of points in the time",
    ],
}

RACER: dict[str, list[str]] = {
    "speed_into_turns_mps": [
        "it braked before every corner",
        "slowed down before taking the turn",
        "it never slowed down going into bends",
        "decelerates before taking a turn",
        "it entered the curves at full speed",
    ],
    "steering_side_changes_per_s": [
        "it weaved left and right all the time",
        "constant zigzagging on the road",
        "the car wobbled from side to side",
        "it kept correcting left and right",
    ],
    "passing_distance_m": [
        "it passed the parked cars very closely",
        "it gave the other cars a wide berth",
        "nearly scraped the cars it overtook",
        "kept a safe distance from the stopped cars",
    ],
    "reaction_s": [
        "it reacted late to the car ahead",
        "steered away the instant a car appeared",
        "no delay avoiding obstacles",
        "a slow response when a car came into view",
    ],
    "steering_rate": [
        "the steering was smooth and gentle",
        "it turned the wheel very quickly",
        "slow smooth steering inputs",
    ],
    "none": ["looks natural", "no idea", "felt like a person", "definitely a bot"],
}
CORPORA = {"apple": PLANTED, "racer": RACER}


def measure(thresholds: list[float], game: str = "apple") -> list[dict[str, float]]:
    from sklearn.metrics import adjusted_rand_score

    from agents.themes import NONE_THEME, load_embedder, theme_comments

    started = time.perf_counter()
    embed = load_embedder()
    loaded = time.perf_counter() - started
    planted = CORPORA[game]
    comments = [text for texts in planted.values() for text in texts]
    truth = [key for key, texts in planted.items() for _ in texts]
    rows = []
    for threshold in thresholds:
        started = time.perf_counter()
        themes = theme_comments(comments, game, embed, threshold=threshold)
        took = time.perf_counter() - started
        found = [""] * len(comments)
        for theme in themes:
            for index in theme.members:
                found[index] = theme.key
        behaviour = [i for i, key in enumerate(truth) if key not in (NONE_THEME, "score")]
        none = [i for i, key in enumerate(truth) if key == NONE_THEME]
        rows.append(
            {
                "threshold": threshold,
                "ari": adjusted_rand_score(truth, found),
                "behaviour_right": sum(found[i] == truth[i] for i in behaviour) / len(behaviour),
                "none_right": sum(found[i] == NONE_THEME for i in none) / len(none),
                "clustered": sum(key.startswith("cluster-") for key in found),
                "seconds": took,
                "load_s": loaded,
            }
        )
        wrong = [
            (truth[i], found[i], comments[i]) for i in range(len(comments)) if found[i] != truth[i]
        ]
        for planted, got, text in wrong:
            print(f"  {threshold:.2f} {planted:>22} -> {got:<22} {text}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--thresholds", type=float, nargs="+",
                        default=[0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45])  # fmt: skip
    parser.add_argument("--game", choices=sorted(CORPORA), default="apple")
    args = parser.parse_args()
    print(f"{sum(len(texts) for texts in CORPORA[args.game].values())} planted comments")
    for row in measure(args.thresholds, args.game):
        print(
            f"threshold {row['threshold']:.2f}: ARI {row['ari']:.2f}, behaviour "
            f"{row['behaviour_right']:.0%} right, none {row['none_right']:.0%}, "
            f"{row['clustered']} clustered ({row['seconds']:.1f} s; model loaded in "
            f"{row['load_s']:.1f} s)"
        )


if __name__ == "__main__":
    main()

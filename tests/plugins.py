"""Plug-in methods for the tests: one that fails mid-run, one that returns NaN positions, and
factories that are not usable."""

import numpy as np

from fusion.sequence import GPSOnly, KeyframeReport, KeyframeStatus


class Failing(GPSOnly):
    name = "failing"

    def add_keyframe(self, keyframe):
        if keyframe.index == 20:
            raise RuntimeError("the plug-in broke at keyframe 20")
        return super().add_keyframe(keyframe)


class NotANumber(GPSOnly):
    name = "nan"

    def positions(self):
        out = super().positions()
        out[5] = np.nan
        return out


def failing(calibration, config):
    return Failing()


def not_a_number(calibration, config):
    return NotANumber()


def no_positions(calibration, config):
    class Half:
        name = "half"

        def add_keyframe(self, keyframe):
            return KeyframeReport(keyframe.index, keyframe.time, KeyframeStatus.SFM)

    return Half()


NOT_CALLABLE = 3

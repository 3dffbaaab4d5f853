"""Small random tissues for the BA-Net data tests: they mesh and solve in a fraction of a second."""

import dataclasses

from banet.samples import SampleConfig
from dissect_env.tissue import TissueConfig

SMALL = SampleConfig(
    tissue=dataclasses.replace(TissueConfig(), radius=(0.016, 0.02), thickness=(0.006, 0.01))
)

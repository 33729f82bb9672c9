"""roboloc.calibrate: establish model parameters against a reference (paper Section V).

Statistics of errors against a reference system (:mod:`~roboloc.calibrate.stats`), family
fits and outlier / NLOS flags (:mod:`~roboloc.calibrate.fit`), Allan deviation of static IMU
records (:mod:`~roboloc.calibrate.allan`), the noise-model file
(:mod:`~roboloc.calibrate.noisefile`), the technique advisor
(:mod:`~roboloc.calibrate.advisor`) and EM estimation of Q and R without a reference
(:mod:`~roboloc.calibrate.em`).
"""

from roboloc.calibrate.advisor import Advice, ModelDescription, SensorFinding, advise, assess
from roboloc.calibrate.allan import NoiseParameters, allan_deviation, noise_parameters
from roboloc.calibrate.em import (
    EMResult,
    LinearGaussianSSM,
    em_qr,
    kalman_loglik,
    kalman_smooth,
    qr_standard_errors,
)
from roboloc.calibrate.fit import (
    FamilyFit,
    FitReport,
    OutlierResult,
    fit_families,
    fit_mixture2,
    fit_normal,
    fit_skew_normal,
    fit_student_t,
    flag_outliers,
)
from roboloc.calibrate.noisefile import NoiseModel, SensorNoise
from roboloc.calibrate.stats import (
    ErrorStatistics,
    ErrorStatisticsND,
    Interval,
    NormalityTest,
    anderson_darling,
    dagostino_k2,
    describe_errors,
    describe_errors_nd,
    describe_table,
    mardia,
    shapiro_wilk,
)

__all__ = [
    "Advice",
    "EMResult",
    "ErrorStatistics",
    "ErrorStatisticsND",
    "FamilyFit",
    "FitReport",
    "Interval",
    "LinearGaussianSSM",
    "ModelDescription",
    "NoiseModel",
    "NoiseParameters",
    "NormalityTest",
    "OutlierResult",
    "SensorFinding",
    "SensorNoise",
    "advise",
    "allan_deviation",
    "anderson_darling",
    "assess",
    "dagostino_k2",
    "describe_errors",
    "describe_errors_nd",
    "describe_table",
    "em_qr",
    "fit_families",
    "fit_mixture2",
    "fit_normal",
    "fit_skew_normal",
    "fit_student_t",
    "flag_outliers",
    "kalman_loglik",
    "kalman_smooth",
    "mardia",
    "noise_parameters",
    "qr_standard_errors",
    "shapiro_wilk",
]

"""roboloc.calibrate: establish model parameters against a reference (paper Section V).

Statistics of errors against a reference system (:mod:`~roboloc.calibrate.stats`), family
fits and outlier / NLOS flags (:mod:`~roboloc.calibrate.fit`), Allan deviation of static IMU
records (:mod:`~roboloc.calibrate.allan`), the noise-model file
(:mod:`~roboloc.calibrate.noisefile`), range-dependent UWB error models with outlier and NLOS
screening for uncleaned data (:mod:`~roboloc.calibrate.rangemodel`), the technique advisor
(:mod:`~roboloc.calibrate.advisor`), EM estimation of Q and R without a reference
(:mod:`~roboloc.calibrate.em`), the three protocols of Section V as simulated campaigns and
their analyses (:mod:`~roboloc.calibrate.protocols`), figures
(:mod:`~roboloc.calibrate.figures`), recorded-data calibrations
(:mod:`~roboloc.calibrate.recorded`) and ``roboloc calibrate`` (:mod:`~roboloc.calibrate.cli`).
"""

from roboloc.calibrate.advisor import Advice, ModelDescription, SensorFinding, advise, assess
from roboloc.calibrate.allan import NoiseParameters, allan_deviation, noise_parameters
from roboloc.calibrate.cli import (
    calibrate_from_cli,
    read_calibration_csv,
    read_campaign,
    simulate_campaign_to_dir,
    write_campaign,
)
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
from roboloc.calibrate.noisefile import NoiseModel, RangeModel, SensorNoise
from roboloc.calibrate.protocols import (
    ImuCalibration,
    ImuTruth,
    ProcessCalibration,
    ProcessTruth,
    RelationFit,
    UwbCalibration,
    UwbTruth,
    analyse_imu,
    analyse_process,
    analyse_static_imu,
    analyse_uwb,
    fit_variance_relation,
    simulate_imu_campaign,
    simulate_process_campaign,
    simulate_scenario_uwb_campaign,
    simulate_static_imu,
    simulate_uwb_campaign,
    simulate_uwb_log,
)
from roboloc.calibrate.rangemodel import (
    NlosScreen,
    RangeErrorFit,
    RangeModelFit,
    fit_range_error,
    screen_anchor_nlos,
    screen_nlos,
    screen_range_rows,
)
from roboloc.calibrate.recorded import (
    LiasLinkCalibration,
    UtilStaticCalibration,
    lias_calibration_table,
    lias_link_calibration,
    util_static_calibration,
)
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
    "ImuCalibration",
    "ImuTruth",
    "Interval",
    "LiasLinkCalibration",
    "LinearGaussianSSM",
    "ModelDescription",
    "NlosScreen",
    "NoiseModel",
    "NoiseParameters",
    "NormalityTest",
    "OutlierResult",
    "ProcessCalibration",
    "ProcessTruth",
    "RangeErrorFit",
    "RangeModel",
    "RangeModelFit",
    "RelationFit",
    "SensorFinding",
    "SensorNoise",
    "UtilStaticCalibration",
    "UwbCalibration",
    "UwbTruth",
    "advise",
    "allan_deviation",
    "analyse_imu",
    "analyse_process",
    "analyse_static_imu",
    "analyse_uwb",
    "anderson_darling",
    "assess",
    "calibrate_from_cli",
    "dagostino_k2",
    "describe_errors",
    "describe_errors_nd",
    "describe_table",
    "em_qr",
    "fit_families",
    "fit_mixture2",
    "fit_normal",
    "fit_range_error",
    "fit_skew_normal",
    "fit_student_t",
    "fit_variance_relation",
    "flag_outliers",
    "kalman_loglik",
    "kalman_smooth",
    "lias_calibration_table",
    "lias_link_calibration",
    "mardia",
    "noise_parameters",
    "qr_standard_errors",
    "read_calibration_csv",
    "read_campaign",
    "screen_anchor_nlos",
    "screen_nlos",
    "screen_range_rows",
    "shapiro_wilk",
    "simulate_campaign_to_dir",
    "simulate_imu_campaign",
    "simulate_process_campaign",
    "simulate_scenario_uwb_campaign",
    "simulate_static_imu",
    "simulate_uwb_campaign",
    "simulate_uwb_log",
    "util_static_calibration",
    "write_campaign",
]

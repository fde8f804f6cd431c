from services.grasp_estimation.config import GraspEstimationConfig
from services.grasp_estimation.service import GraspEstimation
from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(service_main(GraspEstimation, GraspEstimationConfig))

from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(
        service_main(
            "services.grasp_estimation.service:GraspEstimation",
            "services.grasp_estimation.config:GraspEstimationConfig",
        )
    )

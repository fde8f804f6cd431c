from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(
        service_main(
            "services.arm_controller.service:ArmControllerService",
            "services.arm_controller.config:ArmControllerConfig",
        )
    )

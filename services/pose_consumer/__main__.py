from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(
        service_main(
            "services.pose_consumer.service:PoseConsumer", "services.pose_consumer.config:PoseConsumerConfig"
        )
    )

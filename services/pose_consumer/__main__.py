from services.pose_consumer.config import PoseConsumerConfig
from services.pose_consumer.service import PoseConsumer
from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(service_main(PoseConsumer, PoseConsumerConfig))

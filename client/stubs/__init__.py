"""Generated from ``proto/particlepose/v1/pose_estimator.proto`` by ``proto/generate.py``; do not edit.

``pose_estimator_pb2`` holds the messages, ``pose_estimator_pb2_grpc`` the stub and servicer.
A test regenerates them and fails when they differ from the .proto.
"""

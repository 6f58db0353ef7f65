"""parta2.ops"""

"""Test factories shared by the whole suite: raw TartanAirV2 trees and coded stores."""

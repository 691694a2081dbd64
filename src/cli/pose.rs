//! `--start-pose X,Y,Z,YAW`: the robot's tool pose at the input image, for pose-target IDMs.

use ardup_gpu::models::idm::ToolPose;

/// Parses "x,y,z,yaw" (metres, radians); roll and pitch are 0 (the suction cup points down).
pub fn parse_start_pose(s: &str) -> Result<ToolPose, String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| {
            p.trim()
                .parse::<f32>()
                .map_err(|_| format!("{p:?} is not a number"))
        })
        .collect::<Result<_, _>>()?;
    match v[..] {
        [x, y, z, yaw] if v.iter().all(|a| a.is_finite()) => Ok([x, y, z, 0.0, 0.0, yaw]),
        [_, _, _, _] => Err("every value must be finite".into()),
        _ => Err(format!(
            "expected 4 comma-separated values x,y,z,yaw, found {}",
            v.len()
        )),
    }
}

/// The flag's default: HOME_POSE, where every scene and demonstration starts.
pub const HOME_POSE_ARG: &str = "0.25,0.45,0.2,0";

#[cfg(test)]
mod tests {
    use super::*;
    use ardup_gpu::sim::world::HOME_POSE;

    #[test]
    fn poses_parse_with_roll_and_pitch_zero_and_bad_ones_say_why() {
        assert_eq!(
            parse_start_pose("0.1, 0.2,0.3,-1.5"),
            Ok([0.1, 0.2, 0.3, 0.0, 0.0, -1.5])
        );
        assert!(parse_start_pose("1,2,3").unwrap_err().contains("found 3"));
        assert!(parse_start_pose("1,2,x,4").unwrap_err().contains("\"x\""));
        assert!(parse_start_pose("1,2,inf,4")
            .unwrap_err()
            .contains("finite"));
        assert_eq!(parse_start_pose(HOME_POSE_ARG), Ok(HOME_POSE));
    }
}

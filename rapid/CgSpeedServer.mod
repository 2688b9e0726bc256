MODULE CgSpeedServer
    ! cellguard speed server: runs in its own background (SEMISTATIC) task, next to the
    ! user's motion task. See rapid/README.md (install) and proto/WIRE.md (protocol).
    !
    ! - TCP server, one client (the cellguard abb-gateway) at a time.
    ! - Streams JOINT_POSITION (msg_type 10) every cg_joint_period_s, one SocketSend per frame.
    ! - Reads speed frames (msg_type 1310), checks length, type, header, values and that the
    !   sequence advances (modulo 2^31: it wraps to 0); writes the override to the PERS cg_override_pct, which the
    !   motion task applies with SpeedRefresh (CgSpeedMotion.sys).
    ! - No valid speed frame within the last frame's valid_for_ms, socket closed, invalid
    !   frame, or mode stop: StopMove \Quick \AllMotionTasks at once and override 0, and keep
    !   the robot stopped until cg_resume_frames consecutive valid run frames have arrived and
    !   the motion task has acknowledged (cg_override_ack) an override no higher than the
    !   commanded one, held for cg_reaction_s: only then StartMove.
    ! - Time: every timer is a clock restarted when it is armed (a num is a float32: a clock
    !   read after days would step by tens of ms), so no reading exceeds about a second.
    ! - Wrong length (stream desynchronised) or socket closed: close and accept a new client.
    !
    ! Research grade. This is NOT a certified safety function.

    ! ------------------------------------------------------------ protocol constants
    ! Must equal services/cellguard/runtime/wire.py (checked by tests/test_rapid_static.py).
    CONST num CG_MSG_JOINT_POSITION := 10;
    CONST num CG_MSG_SPEED := 1310;
    CONST num CG_MSG_CONTROLLER_STATUS := 1311;
    CONST num CG_COMM_TOPIC := 1;
    ! simple_message ReplyType INVALID (0): every frame here is a topic, not a service reply.
    CONST num CG_REPLY_INVALID := 0;
    CONST num CG_N_JOINT_SLOTS := 10;
    CONST num CG_N_ROBOT_JOINTS := 6;
    CONST num CG_JOINT_POSITION_LENGTH := 56;
    CONST num CG_SPEED_LENGTH := 28;
    CONST num CG_SPEED_FRAME_SIZE := 32;
    CONST num CG_CONTROLLER_STATUS_LENGTH := 36;
    CONST num CG_STATUS_EVERY_N_JOINT_FRAMES := 5;
    CONST num CG_PROGRAM_UNKNOWN := 0;
    CONST num CG_PROGRAM_RUNNING := 1;
    CONST num CG_PROGRAM_STOPPED := 2;
    CONST num CG_TRI_FALSE := 0;
    CONST num CG_TRI_TRUE := 1;
    CONST num CG_MODE_RUN := 0;
    CONST num CG_MODE_STOP := 1;
    CONST num CG_OVERRIDE_MIN_PERCENT := 0;
    CONST num CG_OVERRIDE_MAX_PERCENT := 100;
    CONST num CG_VALID_FOR_MIN_MS := 1;
    CONST num CG_VALID_FOR_MAX_MS := 1000;
    CONST dnum CG_INT32_MAX := 2147483647;
    ! Sequence numbers count 0..CG_INT32_MAX and wrap to 0; "newer" is ahead by less than this.
    CONST dnum CG_SEQ_WINDOW := 1073741824;
    ! The motion program counts as stopped when its timer trap has not beaten for this long, s.
    CONST num CG_BEAT_TIMEOUT_S := 0.3;
    ! The joint clock is restarted once its reading reaches this, seconds.
    CONST num CG_CLOCK_SPAN_S := 1;
    ! The watchdog trap's period: it checks the deadline even while the loop is blocked, s.
    CONST num CG_WATCHDOG_S := 0.01;
    ! A failed start (bad bind address, port in use): wait this long before trying again.
    CONST num CG_RETRY_S := 5;

    ! ------------------------------------------------------------ site configuration
    ! Edit here or on the FlexPendant (Program Data); restart the task to apply. TASK PERS:
    ! this task's own, kept over restarts, not shared with any other task.
    TASK PERS num cg_port := 11300;
    TASK PERS num cg_joint_period_s := 0.008;
    TASK PERS num cg_resume_frames := 5;
    ! Empty: bind to the controller's LAN address (GetSysInfo(\LanIp)).
    TASK PERS string cg_bind_address := "";
    ! The longest time from SpeedRefresh to the robot following it (300-500 ms), seconds.
    TASK PERS num cg_reaction_s := 0.5;
    ! Poll period of the receive loop, seconds.
    CONST num CG_POLL_S := 0.002;

    ! ------------------------------------------------------------ shared with the motion task
    ! Same declarations in CgSpeedMotion.sys: one value shared by both tasks.
    ! Written here: the override the motion task must apply.
    PERS num cg_override_pct := 0;
    ! Written by the motion task right after each SpeedRefresh: the override it applied
    ! (-1: none yet).
    PERS num cg_override_ack := -1;
    ! Counted up by the motion task's timer trap (it runs only while the program executes).
    PERS num cg_motion_beat := 0;

    ! ------------------------------------------------------------ state
    CONST num CG_STATE_WAITING := 0;
    CONST num CG_STATE_STOPPED := 1;
    CONST num CG_STATE_RUNNING := 2;
    LOCAL VAR num cg_state := 0;
    LOCAL VAR bool cg_held := FALSE;
    LOCAL VAR bool cg_broken := FALSE;
    LOCAL VAR bool cg_have_seq := FALSE;
    LOCAL VAR bool cg_have_deadline := FALSE;
    LOCAL VAR num cg_valid_for_s := 0;
    LOCAL VAR num cg_resume_count := 0;
    LOCAL VAR bool cg_resume_pending := FALSE;
    LOCAL VAR dnum cg_last_seq := 0;
    LOCAL VAR dnum cg_joint_seq := 0;
    LOCAL VAR dnum cg_status_seq := 0;
    LOCAL VAR num cg_status_count := 0;
    LOCAL VAR num cg_beat_seen := -1;
    LOCAL VAR num cg_joint_due_s := 0;
    LOCAL VAR num cg_ack_seen := -1;
    LOCAL VAR bool cg_ack_settled := FALSE;
    ! The highest override the path planner may still be applying (100 until known).
    LOCAL VAR num cg_ack_ceiling := 100;
    LOCAL VAR num cg_last_errno := 0;
    LOCAL VAR bool cg_watchdog_fired := FALSE;
    LOCAL VAR intnum cg_watchdog_int;
    ! Time since the last valid speed frame (restarted at each one).
    LOCAL VAR clock cg_frame_clock;
    ! Time since the joint schedule's origin (restarted once a second).
    LOCAL VAR clock cg_joint_clock;
    ! Time since the motion task's acknowledgement last changed.
    LOCAL VAR clock cg_ack_clock;
    ! Time since the motion task's heartbeat last changed.
    LOCAL VAR clock cg_beat_clock;
    LOCAL VAR socketdev cg_server;
    LOCAL VAR socketdev cg_client;
    LOCAL VAR rawbytes cg_tx;
    LOCAL VAR rawbytes cg_status_tx;
    LOCAL VAR rawbytes cg_rx;
    LOCAL VAR num cg_q_rad{10};

    ! Fields of the last received speed frame (names as in cellguard.runtime.wire.SPEED_LAYOUT).
    LOCAL VAR num cg_rx_length := 0;
    LOCAL VAR num cg_rx_msg_type := 0;
    LOCAL VAR num cg_rx_comm_type := 0;
    LOCAL VAR num cg_rx_reply_code := 0;
    LOCAL VAR dnum cg_rx_seq := 0;
    LOCAL VAR num cg_rx_override_percent := 0;
    LOCAL VAR num cg_rx_mode := 0;
    LOCAL VAR num cg_rx_valid_for_ms := 0;

    PROC main()
        ! Safe state first: hold the robot until a client sends valid run frames.
        CgStop "task start", CG_STATE_WAITING;
        ClkReset cg_ack_clock;
        ClkStart cg_ack_clock;
        cg_ack_seen := -1;
        cg_ack_settled := FALSE;
        cg_ack_ceiling := 100;
        ! The deadline also from a timer trap: a SocketSend that blocks (the PC stopped reading,
        ! its receive window full) must not keep the robot running past valid_for_ms.
        IDelete cg_watchdog_int;
        CONNECT cg_watchdog_int WITH CgWatchdogTrap;
        ITimer CG_WATCHDOG_S, cg_watchdog_int;
        CgListen;
        WHILE TRUE DO
            CgAccept;
            CgServe;
            CgCloseClient;
        ENDWHILE
    ERROR
        ! Anything unexpected (a bad bind address, the port in use): stop the robot, log once
        ! per kind of error, wait, restart the task from main. Never a tight retry loop.
        CgStop "internal error", CG_STATE_WAITING;
        IF ERRNO <> cg_last_errno THEN
            ErrWrite \W, "cellguard: task error", "Robot stopped; the speed server restarts in 5 s.",
                \RL2:="ERRNO " + ValToStr(ERRNO);
            cg_last_errno := ERRNO;
        ENDIF
        WaitTime CG_RETRY_S;
        ExitCycle;
    ENDPROC

    ! ------------------------------------------------------------ connection handling

    LOCAL PROC CgListen()
        VAR string address;
        address := cg_bind_address;
        IF address = "" address := GetSysInfo(\LanIp);
        IF SocketGetStatus(cg_server) <> SOCKET_CLOSED SocketClose cg_server;
        SocketCreate cg_server;
        SocketBind cg_server, address, cg_port;
        SocketListen cg_server;
        TPWrite "cellguard: listening on " + address + ":" + ValToStr(cg_port);
    ENDPROC

    LOCAL PROC CgAccept()
        VAR string client_address;
        CgCloseClient;
        SocketAccept cg_server, cg_client \ClientAddress:=client_address \Time:=WAIT_MAX;
        TPWrite "cellguard: client " + client_address + " connected";
        cg_state := CG_STATE_STOPPED;
        cg_broken := FALSE;
        cg_have_seq := FALSE;
        cg_have_deadline := FALSE;
        cg_resume_count := 0;
        cg_resume_pending := FALSE;
        cg_last_errno := 0;
        ClkReset cg_joint_clock;
        ClkStart cg_joint_clock;
        cg_joint_due_s := 0;
    ENDPROC

    LOCAL PROC CgCloseClient()
        IF SocketGetStatus(cg_client) <> SOCKET_CLOSED SocketClose cg_client;
    ENDPROC

    LOCAL PROC CgServe()
        WHILE NOT cg_broken DO
            CgJointTick;
            ! Read only whole frames: SocketPeek says how many bytes are waiting.
            WHILE (NOT cg_broken) AND (SocketPeek(cg_client) >= CG_SPEED_FRAME_SIZE) DO
                CgReceiveFrame;
            ENDWHILE
            IF cg_have_deadline THEN
                IF ClkRead(cg_frame_clock \HighRes) > cg_valid_for_s THEN
                    cg_have_deadline := FALSE;
                    cg_resume_count := 0;
                    cg_resume_pending := FALSE;
                    IF cg_state = CG_STATE_RUNNING CgStop "timeout: no valid speed frame within valid_for_ms", CG_STATE_STOPPED;
                ENDIF
            ENDIF
            CgWatchAck;
            IF cg_resume_pending CgTryStart;
            WaitTime CG_POLL_S;
        ENDWHILE
        CgStop "stream desynchronised: reconnect", CG_STATE_WAITING;
    ERROR
        IF ERRNO = ERR_SOCK_CLOSED THEN
            SkipWarn;
            CgStop "socket closed", CG_STATE_WAITING;
            RETURN;
        ENDIF
        IF ERRNO = ERR_SOCK_TIMEOUT THEN
            SkipWarn;
            CgStop "socket timeout", CG_STATE_WAITING;
            RETURN;
        ENDIF
        RAISE;
    ENDPROC

    ! ------------------------------------------------------------ controller -> PC

    ! The one place where degrees become radians: CJointT gives degrees, the wire carries
    ! radians. Slots 7..10 are sent as 0.
    LOCAL PROC CgJointsToRad(robjoint joints_deg)
        cg_q_rad{1} := joints_deg.rax_1 * pi / 180;
        cg_q_rad{2} := joints_deg.rax_2 * pi / 180;
        cg_q_rad{3} := joints_deg.rax_3 * pi / 180;
        cg_q_rad{4} := joints_deg.rax_4 * pi / 180;
        cg_q_rad{5} := joints_deg.rax_5 * pi / 180;
        cg_q_rad{6} := joints_deg.rax_6 * pi / 180;
        FOR i FROM CG_N_ROBOT_JOINTS + 1 TO CG_N_JOINT_SLOTS DO
            cg_q_rad{i} := 0;
        ENDFOR
    ENDPROC

    ! A joint frame when one is due; the schedule keeps its phase (a frame every
    ! cg_joint_period_s on average), restarting its clock once a second.
    LOCAL PROC CgJointTick()
        VAR num elapsed_s;
        elapsed_s := ClkRead(cg_joint_clock \HighRes);
        IF elapsed_s < cg_joint_due_s RETURN;
        cg_joint_due_s := cg_joint_due_s + cg_joint_period_s;
        IF cg_joint_due_s < elapsed_s cg_joint_due_s := elapsed_s + cg_joint_period_s;
        IF elapsed_s >= CG_CLOCK_SPAN_S THEN
            ClkReset cg_joint_clock;
            ClkStart cg_joint_clock;
            cg_joint_due_s := cg_joint_due_s - elapsed_s;
        ENDIF
        CgSendJoints;
        cg_status_count := cg_status_count + 1;
        IF cg_status_count >= CG_STATUS_EVERY_N_JOINT_FRAMES THEN
            cg_status_count := 0;
            CgSendStatus;
        ENDIF
    ENDPROC

    ! The motion program's state from its heartbeat (cg_motion_beat, counted by its timer trap).
    LOCAL FUNC num CgProgramState()
        IF cg_motion_beat <> cg_beat_seen THEN
            cg_beat_seen := cg_motion_beat;
            ClkReset cg_beat_clock;
            ClkStart cg_beat_clock;
            RETURN CG_PROGRAM_RUNNING;
        ENDIF
        IF cg_beat_seen < 0 RETURN CG_PROGRAM_UNKNOWN;
        IF ClkRead(cg_beat_clock \HighRes) < CG_BEAT_TIMEOUT_S RETURN CG_PROGRAM_RUNNING;
        RETURN CG_PROGRAM_STOPPED;
    ENDFUNC

    ! Controller status (proto/WIRE.md, msg_type 1311): what the motion task applied, what was
    ! ordered, the program state, StopMove held, the applied value settled.
    LOCAL PROC CgSendStatus()
        VAR num program_state;
        VAR num held;
        VAR num settled;
        program_state := CgProgramState();
        held := CG_TRI_FALSE;
        IF cg_held held := CG_TRI_TRUE;
        settled := CG_TRI_FALSE;
        IF cg_ack_settled settled := CG_TRI_TRUE;
        cg_status_seq := cg_status_seq + 1;
        IF cg_status_seq > CG_INT32_MAX cg_status_seq := 0;
        ClearRawBytes cg_status_tx;
        PackRawBytes CG_CONTROLLER_STATUS_LENGTH, cg_status_tx, 1 \IntX:=DINT;
        PackRawBytes CG_MSG_CONTROLLER_STATUS, cg_status_tx, 5 \IntX:=DINT;
        PackRawBytes CG_COMM_TOPIC, cg_status_tx, 9 \IntX:=DINT;
        PackRawBytes CG_REPLY_INVALID, cg_status_tx, 13 \IntX:=DINT;
        PackRawBytes cg_status_seq, cg_status_tx, 17 \IntX:=DINT;
        PackRawBytes cg_override_ack, cg_status_tx, 21 \Float4;
        PackRawBytes cg_override_pct, cg_status_tx, 25 \Float4;
        PackRawBytes program_state, cg_status_tx, 29 \IntX:=DINT;
        PackRawBytes held, cg_status_tx, 33 \IntX:=DINT;
        PackRawBytes settled, cg_status_tx, 37 \IntX:=DINT;
        SocketSend cg_client \RawData:=cg_status_tx;
    ENDPROC

    LOCAL PROC CgSendJoints()
        VAR jointtarget joints;
        joints := CJointT();
        CgJointsToRad joints.robax;
        cg_joint_seq := cg_joint_seq + 1;
        IF cg_joint_seq > CG_INT32_MAX cg_joint_seq := 0;
        ClearRawBytes cg_tx;
        PackRawBytes CG_JOINT_POSITION_LENGTH, cg_tx, 1 \IntX:=DINT;
        PackRawBytes CG_MSG_JOINT_POSITION, cg_tx, 5 \IntX:=DINT;
        PackRawBytes CG_COMM_TOPIC, cg_tx, 9 \IntX:=DINT;
        PackRawBytes CG_REPLY_INVALID, cg_tx, 13 \IntX:=DINT;
        PackRawBytes cg_joint_seq, cg_tx, 17 \IntX:=DINT;
        PackRawBytes cg_q_rad{1}, cg_tx, 21 \Float4;
        PackRawBytes cg_q_rad{2}, cg_tx, 25 \Float4;
        PackRawBytes cg_q_rad{3}, cg_tx, 29 \Float4;
        PackRawBytes cg_q_rad{4}, cg_tx, 33 \Float4;
        PackRawBytes cg_q_rad{5}, cg_tx, 37 \Float4;
        PackRawBytes cg_q_rad{6}, cg_tx, 41 \Float4;
        PackRawBytes cg_q_rad{7}, cg_tx, 45 \Float4;
        PackRawBytes cg_q_rad{8}, cg_tx, 49 \Float4;
        PackRawBytes cg_q_rad{9}, cg_tx, 53 \Float4;
        PackRawBytes cg_q_rad{10}, cg_tx, 57 \Float4;
        ! One SocketSend per frame (the client has Nagle off; so must the frame be whole).
        SocketSend cg_client \RawData:=cg_tx;
    ENDPROC

    ! ------------------------------------------------------------ PC -> controller

    LOCAL PROC CgReceiveFrame()
        VAR bool gap;
        ClearRawBytes cg_rx;
        SocketReceive cg_client \RawData:=cg_rx \ReadNoOfBytes:=CG_SPEED_FRAME_SIZE \Time:=1;
        UnpackRawBytes cg_rx, 1, cg_rx_length \IntX:=DINT;
        UnpackRawBytes cg_rx, 5, cg_rx_msg_type \IntX:=DINT;
        UnpackRawBytes cg_rx, 9, cg_rx_comm_type \IntX:=DINT;
        UnpackRawBytes cg_rx, 13, cg_rx_reply_code \IntX:=DINT;
        UnpackRawBytes cg_rx, 17, cg_rx_seq \IntX:=DINT;
        UnpackRawBytes cg_rx, 21, cg_rx_override_percent \Float4;
        UnpackRawBytes cg_rx, 25, cg_rx_mode \IntX:=DINT;
        UnpackRawBytes cg_rx, 29, cg_rx_valid_for_ms \IntX:=DINT;
        IF cg_rx_length <> CG_SPEED_LENGTH THEN
            ! Not a 28-byte frame: the 32-byte reads no longer meet frame boundaries.
            cg_broken := TRUE;
            CgStop "bad_length " + ValToStr(cg_rx_length), CG_STATE_WAITING;
            RETURN;
        ENDIF
        IF cg_rx_msg_type <> CG_MSG_SPEED THEN
            CgReject "unknown_type " + ValToStr(cg_rx_msg_type);
            RETURN;
        ENDIF
        IF cg_rx_comm_type <> CG_COMM_TOPIC THEN
            CgReject "bad_comm_type " + ValToStr(cg_rx_comm_type);
            RETURN;
        ENDIF
        IF cg_rx_reply_code <> CG_REPLY_INVALID THEN
            CgReject "bad_reply_code " + ValToStr(cg_rx_reply_code);
            RETURN;
        ENDIF
        ! Written so that a NaN (every comparison false) is rejected too.
        IF NOT ((cg_rx_override_percent >= CG_OVERRIDE_MIN_PERCENT) AND (cg_rx_override_percent <= CG_OVERRIDE_MAX_PERCENT)) THEN
            CgReject "bad_value override_percent";
            RETURN;
        ENDIF
        IF (cg_rx_mode <> CG_MODE_RUN) AND (cg_rx_mode <> CG_MODE_STOP) THEN
            CgReject "bad_value mode " + ValToStr(cg_rx_mode);
            RETURN;
        ENDIF
        IF (cg_rx_valid_for_ms < CG_VALID_FOR_MIN_MS) OR (cg_rx_valid_for_ms > CG_VALID_FOR_MAX_MS) THEN
            CgReject "bad_value valid_for_ms " + ValToStr(cg_rx_valid_for_ms);
            RETURN;
        ENDIF
        IF cg_have_seq AND (NOT CgSeqNewer(cg_rx_seq, cg_last_seq)) THEN
            CgReject "bad_sequence " + ValToStr(cg_rx_seq) + " after " + ValToStr(cg_last_seq);
            RETURN;
        ENDIF
        ! A valid frame: restart the deadline's clock.
        gap := (NOT cg_have_deadline) OR (ClkRead(cg_frame_clock \HighRes) > cg_valid_for_s);
        ClkReset cg_frame_clock;
        ClkStart cg_frame_clock;
        cg_valid_for_s := cg_rx_valid_for_ms / 1000;
        cg_have_deadline := TRUE;
        cg_last_seq := cg_rx_seq;
        cg_have_seq := TRUE;
        IF cg_rx_mode = CG_MODE_STOP THEN
            cg_resume_count := 0;
            CgStop "stop_command", CG_STATE_STOPPED;
            RETURN;
        ENDIF
        IF (cg_state = CG_STATE_RUNNING) OR cg_resume_pending THEN
            ! Write only changes: each write of the PERS fires the motion task's IPers trap.
            IF cg_rx_override_percent <> cg_override_pct cg_override_pct := cg_rx_override_percent;
            RETURN;
        ENDIF
        ! Stopped: resume after cg_resume_frames consecutive valid run frames, each within
        ! the previous frame's valid_for_ms.
        IF gap THEN
            cg_resume_count := 1;
        ELSE
            cg_resume_count := cg_resume_count + 1;
        ENDIF
        IF cg_resume_count >= cg_resume_frames CgResume cg_rx_override_percent;
    ERROR
        ! UnpackRawBytes of an unrepresentable float and similar: reject the frame.
        IF (ERRNO = ERR_SOCK_CLOSED) OR (ERRNO = ERR_SOCK_TIMEOUT) RAISE;
        SkipWarn;
        CgReject "bad_value: cannot unpack (ERRNO " + ValToStr(ERRNO) + ")";
        RETURN;
    ENDPROC

    ! The sequence rule (cellguard.runtime.wire.sequence_is_newer): seq is ahead of last by less than
    ! CG_SEQ_WINDOW counting modulo 2^31, so the gateway's wrap from CG_INT32_MAX to 0 goes on
    ! (after 49.7 days at 500 frames/s) while a repeated or older number is refused. A dnum is
    ! exact far beyond these sums.
    LOCAL FUNC bool CgSeqNewer(dnum seq, dnum last)
        VAR dnum ahead;
        ahead := seq - last;
        WHILE ahead < 0 DO
            ahead := ahead + CG_INT32_MAX + 1;
        ENDWHILE
        WHILE ahead > CG_INT32_MAX DO
            ahead := ahead - CG_INT32_MAX - 1;
        ENDWHILE
        RETURN (ahead > 0) AND (ahead < CG_SEQ_WINDOW);
    ENDFUNC

    ! ------------------------------------------------------------ stop and resume

    ! Every CG_WATCHDOG_S, whatever the loop is doing: past the deadline while running, stop.
    ! Only StopMove and flags here; the loop does the rest (CgStop) when it runs again.
    LOCAL TRAP CgWatchdogTrap
        IF cg_have_deadline AND (cg_state = CG_STATE_RUNNING) AND (NOT cg_held) THEN
            IF ClkRead(cg_frame_clock \HighRes) > cg_valid_for_s THEN
                CgHaltMotion;
                cg_held := TRUE;
                cg_watchdog_fired := TRUE;
            ENDIF
        ENDIF
    ENDTRAP

    ! A frame that is well delimited but invalid: stop, stay connected.
    LOCAL PROC CgReject(string reason)
        cg_resume_count := 0;
        cg_have_deadline := FALSE;
        CgStop "invalid frame: " + reason, CG_STATE_STOPPED;
    ENDPROC

    ! Stop at once (no reaction delay): StopMove for every motion task, and override 0, so
    ! that a later StartMove cannot find the path planner at the speed from before the stop.
    LOCAL PROC CgStop(string reason, num new_state)
        IF NOT cg_held THEN
            ! CgSpeedHalt_RW6.sys: StopMove \Quick \AllMotionTasks; CgSpeedHalt_RW7.sys: no \Quick.
            CgHaltMotion;
            cg_held := TRUE;
            ErrWrite \W, "cellguard: robot stopped", reason;
        ENDIF
        IF cg_watchdog_fired THEN
            ErrWrite \W, "cellguard: robot stopped by the watchdog", "The loop was blocked (a SocketSend?) past valid_for_ms.";
            cg_watchdog_fired := FALSE;
        ENDIF
        IF cg_override_pct <> 0 cg_override_pct := 0;
        cg_resume_count := 0;
        cg_resume_pending := FALSE;
        cg_state := new_state;
    ENDPROC

    ! Enough valid run frames: order the override; StartMove follows in CgTryStart once the
    ! motion task has applied it.
    LOCAL PROC CgResume(num override_percent)
        IF override_percent <> cg_override_pct cg_override_pct := override_percent;
        cg_resume_pending := TRUE;
    ENDPROC

    ! The motion task's acknowledgement: cg_ack_ceiling is the highest override acknowledged
    ! since the last one that held for cg_reaction_s (once an acknowledged value has held that
    ! long, every SpeedRefresh executed before it has acted on the robot).
    LOCAL PROC CgWatchAck()
        IF cg_override_ack <> cg_ack_seen THEN
            cg_ack_seen := cg_override_ack;
            IF cg_ack_seen > cg_ack_ceiling cg_ack_ceiling := cg_ack_seen;
            ClkReset cg_ack_clock;
            ClkStart cg_ack_clock;
            cg_ack_settled := FALSE;
        ENDIF
        IF NOT cg_ack_settled THEN
            IF ClkRead(cg_ack_clock \HighRes) >= cg_reaction_s THEN
                cg_ack_settled := TRUE;
                cg_ack_ceiling := cg_ack_seen;
            ENDIF
        ENDIF
    ENDPROC

    ! StartMove only when the robot cannot restart faster than commanded: an override has
    ! been acknowledged and none the planner may still apply is above cg_override_pct.
    LOCAL PROC CgTryStart()
        IF (cg_override_ack < 0) OR (cg_ack_ceiling > cg_override_pct) RETURN;
        cg_resume_pending := FALSE;
        IF cg_held THEN
            StartMove \AllMotionTasks;
            cg_held := FALSE;
            TPWrite "cellguard: resumed at " + ValToStr(cg_override_ack) + " %";
        ENDIF
        cg_state := CG_STATE_RUNNING;
    ERROR
        ! StartMove refused (e.g. the motion task is not executing): stay stopped, say so.
        SkipWarn;
        cg_resume_count := 0;
        IF ERRNO <> cg_last_errno THEN
            ErrWrite \W, "cellguard: StartMove failed", "Robot stays stopped.", \RL2:="ERRNO " + ValToStr(ERRNO);
            cg_last_errno := ERRNO;
        ENDIF
        RETURN;
    ENDPROC
ENDMODULE
